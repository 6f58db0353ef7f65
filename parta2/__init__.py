"""parta2 — Part-A² net (From Points to Parts) LiDAR 3D object detection.

The public Python entry point is :class:`parta2.Detector` (imported lazily so
that ``import parta2`` stays cheap for the CLI and the data tools).
"""

from parta2.version import __version__

__all__ = ["Detector", "__version__"]


def __getattr__(name):
    if name == "Detector":
        from parta2.engine.inference import Detector

        return Detector
    raise AttributeError(f"module 'parta2' has no attribute {name!r}")
