"""How CPU work shares torch's intra-op threads: fewer for small ops, two blocks at once.

:func:`at_most`: waking a second OpenMP thread costs more than it saves for ops of a few
thousand elements or GEMMs of a few rows, and with passive waiting (what the ``parta2``
command sets) every parallel region pays a wake-up: such blocks run on fewer threads than
torch's setting. Their users name the measured reason next to the count they pass.

:func:`side_by_side`: two independent blocks of such ops (the two halves of a sparse
convolution's pairs; its input and weight gradients) each on half of the threads, at the
same time. ATen releases the GIL inside each op, so a second Python thread keeps the second
core busy where splitting every op's rows between two OpenMP threads does not.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, wait
from typing import TypeVar

import torch

__all__ = ["at_most", "side_by_side", "SMALL_OPS", "SIDE_BY_SIDE"]

A = TypeVar("A")
B = TypeVar("B")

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


#: Whether :func:`side_by_side` runs its blocks at once when torch has two or more threads
#: (False: one after the other, on torch's count). The sparse convolutions' results are the
#: same bits either way. On 2 threads their halves side by side made the demo model's
#: inference 447-475 ms per frame against 523-539 one after the other (557-560 on 1
#: thread), and the bench_sparse UNet's float32 forward + backward 1135 against 1221 ms
#: (1675 on 1; AMD Zen 5, passive OpenMP; benchmarks/RESULTS.md). The environment
#: variable ``PARTA2_SIDE_BY_SIDE=0`` sets it off at import.
SIDE_BY_SIDE: bool = os.environ.get("PARTA2_SIDE_BY_SIDE", "1").strip() != "0"

_pool: tuple[int, ThreadPoolExecutor] | None = None
_pool_lock = threading.Lock()
_inside = threading.local()


def _second_thread() -> ThreadPoolExecutor:
    """The process's one helper thread (a new one after a fork: threads do not survive it)."""
    global _pool
    with _pool_lock:
        if _pool is None or _pool[0] != os.getpid():
            _pool = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="parta2-side"))
        return _pool[1]


def side_by_side(first: Callable[[], A], second: Callable[[], B],
                 device: torch.device | str = "cpu", threads: int | None = None) -> tuple[A, B]:
    """``(first(), second())``, at the same time on the CPU when there are >= 2 threads.

    The blocks must be independent: neither may write what the other reads or writes.
    ``threads`` (default torch's count) are shared: each block runs on half of them, but on
    no more than torch's count at the call (so a block of capped ops stays capped).
    ``second`` runs in a helper thread with this thread's grad and inference mode. One
    after the other (``first``, then ``second``, on torch's count) on another device, with
    fewer threads, when :data:`SIDE_BY_SIDE` is off, while a graph is captured, and inside
    a block of a running ``side_by_side``. An error of ``first`` is raised after ``second``
    has ended; else an error of ``second`` is raised."""
    n = torch.get_num_threads() if threads is None else threads
    if (not SIDE_BY_SIDE or n < 2 or torch.device(device).type != "cpu"
            or getattr(_inside, "active", False) or torch.compiler.is_compiling()
            or torch.jit.is_tracing()):
        return first(), second()
    half = min(n // 2, torch.get_num_threads())
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def run_second() -> B:
        torch.set_num_threads(half)  # this thread's own OpenMP and MKL counts
        _inside.active = True
        try:
            with torch.inference_mode(inference), torch.set_grad_enabled(grad):
                return second()
        finally:
            _inside.active = False

    with at_most(half, device):
        future = _second_thread().submit(run_second)
        _inside.active = True
        try:
            a = first()
        finally:
            _inside.active = False
            wait([future])
    return a, future.result()
