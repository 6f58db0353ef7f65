"""Fewer intra-op threads for a block of small CPU ops.

Waking a second OpenMP thread costs more than it saves for ops of a few thousand elements
or GEMMs of a few rows, and with passive waiting (what the ``parta2`` command sets) every
parallel region pays a wake-up: such blocks run on fewer threads than torch's setting.
Their users name the measured reason next to the count they pass.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["at_most", "SMALL_OPS"]

#: Threads of the blocks of small ops in the detector: the proposal layer (top-k, rotated
#: NMS), RoI-aware pooling's forward (its backward in training runs on torch's count) and the
#: final NMS. With the demo model on 2 threads they took 17-19,
#: 20-27 and 4-5 ms per frame against 10-11, 16-19 and 3 on 1 (AMD Zen 5, passive OpenMP,
#: benchmarks/bench_detector.py --checkpoint; benchmarks/RESULTS.md).
SMALL_OPS: int | None = 1


@contextlib.contextmanager
def at_most(threads: int | None, device: torch.device | str = "cpu") -> Iterator[None]:
    """Inside the block, at most ``threads`` intra-op threads for CPU work (``None``, another
    device, or already that few: unchanged); torch's count is back afterwards."""
    n = torch.get_num_threads()
    if threads is None or torch.device(device).type != "cpu" or n <= threads:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(n)
