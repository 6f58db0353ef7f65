"""parta2 — Part-A² net (From Points to Parts) LiDAR 3D object detection.

The public Python entry point is :class:`parta2.Detector` (imported lazily so
that ``import parta2`` stays cheap for the CLI and the data tools).

Importing parta2 before torch sets OpenMP's passive waiting, as the ``parta2`` command
does, unless the environment already chooses (:func:`parta2.machine.apply_openmp_policy`:
beside any other busy process, libgomp's spinning made 2 threads slower than 1). Imported
after torch, it changes nothing: the OpenMP runtime has read its settings by then.

The import leaves malloc alone: the ``parta2`` command, ``Detector``, training and evaluation
ask glibc to reuse freed large blocks (:func:`parta2.machine.apply_malloc_policy`).
"""

import sys as _sys

from parta2.machine import apply_openmp_policy as _apply_openmp_policy
from parta2.version import __version__

if "torch" not in _sys.modules:
    _apply_openmp_policy()

__all__ = ["Detector", "__version__"]


def __getattr__(name):
    if name == "Detector":
        from parta2.engine.inference import Detector

        return Detector
    raise AttributeError(f"module 'parta2' has no attribute {name!r}")
