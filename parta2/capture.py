"""Whether parta2 is being captured as a graph (``parta2.export``).

While ``torch.export`` traces the detector, no Python decision may depend on a tensor's
value. Every place where parta2 takes such a decision eagerly — an input value check, an
early return on an empty set, a size-dependent algorithm — asks :func:`capturing` and then
takes its graph form, which computes the same result (docs/export.md lists them). One
switch, so that the graph forms are found by one name.
"""

from __future__ import annotations

import torch

__all__ = ["capturing"]


def capturing() -> bool:
    """True while ``torch.export`` (or another exporting tracer) captures the model."""
    return torch.compiler.is_exporting()
