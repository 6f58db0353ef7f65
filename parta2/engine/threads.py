"""Intra-op threads by what the other processes leave free (``ThreadGovernor``).

Why: on a 2-core CPU a 2-thread op loses to 1 thread as soon as any other process keeps a
core busy (a second run, dataloader workers, a browser): every parallel region waits for
its descheduled partner thread. Passive OpenMP waiting (:func:`parta2.machine.
apply_openmp_policy`) bounds the loss but does not remove it: on an AMD EPYC Zen 5 with one
busy neighbour process the sparse UNet forward took 718 ms on 2 threads and 546 ms on 1
(11-50 % slower on 2 threads in three sittings; forward + backward 9-34 % slower in two and
20 % faster in one: benchmarks/RESULTS.md). Spinning instead of sleeping made it far worse
(1262 ms with ``GOMP_SPINCOUNT=10000``).

So the governor measures, between two calls of :meth:`ThreadGovernor.decide` at least
``interval`` seconds apart, how many of this process's CPUs the *other* processes used
(Linux ``/proc/stat`` for the CPUs in this process's affinity mask, less this process's own
``/proc/self/stat`` time), and :meth:`ThreadGovernor.applied` runs the next piece of work
with ``torch.set_num_threads`` set to the CPUs they leave free: all the threads it started
with on a quiet machine, fewer beside busy neighbours (never below 1, never above the
caller's count). Hysteresis keeps it from flapping: a thread is given up when the others
reach more than ``DOWN`` of a core into the CPUs the threads use, and taken back when
they leave more than ``1 - UP`` of one free beside them.

The callers apply it around whole pieces of work: each training step
(``train.adaptive_threads``), each frame of ``evaluate_model`` and of ``Detector.detect``.
``PARTA2_ADAPTIVE_THREADS=0`` switches it off everywhere.

Caveats. torch's thread count is per OS thread for OpenMP, and a thread started *inside*
a governed block takes the lowered count as its own for good. Where ``/proc/stat`` numbers
the CPUs otherwise than the affinity mask (LXCFS containers), the others' use is
undercounted and the governor gives up fewer threads than it should. Outputs do not depend
on it where the ops are thread-count independent (the sparse engine is, bitwise); torch's
dense convolutions may round differently with a different thread count (gradients of the
demo model differed by at most 7e-7 between 1 and 2 threads), so a training run that must
repeat bitwise should set ``train.adaptive_threads=false``.

Elsewhere (no ``/proc``) the governor keeps the thread count it started with.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import time
from collections.abc import Callable, Iterator

import torch

from parta2.machine import usable_cores, usable_cpus

__all__ = ["ThreadGovernor", "adaptive_threads_enabled", "read_cpu_busy", "read_self_cpu"]

ENV_SWITCH = "PARTA2_ADAPTIVE_THREADS"
#: hysteresis (cores): with C CPUs and n threads, a thread is given up when the others use
#: more than C - n + DOWN cores, taken back when they use less than C - n - 1 + UP. With 2
#: CPUs and 2 threads, a neighbour using more than 0.6 of a core sends the governor to 1
#: thread; below 0.3 it returns to 2
DOWN, UP = 0.6, 0.3
_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def adaptive_threads_enabled() -> bool:
    """False when ``PARTA2_ADAPTIVE_THREADS`` is ``0``/``false``/``no``/``off``."""
    return os.environ.get(ENV_SWITCH, "1").strip().lower() not in ("0", "false", "no", "off")


def read_cpu_busy(cpus: set[int] | None = None, path: str = "/proc/stat") -> float | None:
    """Busy seconds (all processes; everything but idle and iowait; steal counts as busy) of
    the CPUs ``cpus`` (default: :func:`parta2.machine.usable_cpus`) since boot; None without a readable
    ``/proc/stat``."""
    if cpus is None:
        cpus = usable_cpus()
    try:
        with open(path) as f:
            lines = f.read().splitlines()
        busy = 0
        for line in lines:
            if not line.startswith("cpu") or line.startswith("cpu "):
                continue
            name, _, rest = line.partition(" ")
            if cpus is not None and int(name[3:]) not in cpus:
                continue
            v = [int(x) for x in rest.split()]
            # user nice system idle iowait irq softirq steal [guest guest_nice: in user/nice]
            busy += sum(v[:8]) - v[3] - v[4]
    except (OSError, ValueError, IndexError):
        return None
    return busy / _TICK


def read_self_cpu(path: str = "/proc/self/stat") -> float | None:
    """CPU seconds (user + system, all threads) of this process; None without ``/proc``."""
    try:
        with open(path) as f:
            fields = f.read().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15)
    except (OSError, ValueError, IndexError):
        return None


class ThreadGovernor:
    """Sets torch's intra-op threads to what the other processes leave free (module docstring).

    Args:
        max_threads: the most threads to use (default: ``torch.get_num_threads()`` now).
        cpus: how many CPUs this process may use (default: its affinity mask's count, read
            once, as the mask whose busy time :func:`read_cpu_busy` sums): the free ones are
            these less what the others use.
        interval: the shortest measuring window (s); :meth:`decide` calls in between keep the
            current choice and let the window grow.
        enabled: off: :meth:`applied` never changes anything (default:
            :func:`adaptive_threads_enabled`).
        busy / own / clock: the readers (seconds; tests pass fakes): all processes' busy CPU
            time of this process's CPUs (default :func:`read_cpu_busy`), this process's CPU
            time (:func:`read_self_cpu`), a monotonic clock.
        set_threads: how a thread count is applied (default ``torch.set_num_threads``).

    One governor may serve several threads (a shared ``Detector``): its decisions are
    locked, and each thread's count is its own.
    """

    def __init__(self, max_threads: int | None = None, *, cpus: int | None = None,
                 interval: float = 0.5, enabled: bool | None = None,
                 busy: Callable[[], float | None] | None = None,
                 own: Callable[[], float | None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 set_threads: Callable[[int], None] | None = None) -> None:
        self.max_threads = max(1, int(max_threads if max_threads is not None
                                      else torch.get_num_threads()))
        mask = usable_cpus()
        if cpus is None:
            cpus = len(mask) if mask else usable_cores()
        self.cpus = max(1, int(cpus))
        self.threads = self.max_threads
        self.interval = float(interval)
        self.enabled = (adaptive_threads_enabled() if enabled is None else bool(enabled)) \
            and self.max_threads > 1
        self._busy = busy or functools.partial(read_cpu_busy, mask)
        self._own = own or read_self_cpu
        self._clock = clock
        self._set = set_threads or torch.set_num_threads
        self._lock = threading.Lock()
        #: the others' CPU use (cores) in the last window; None before the first one
        self.others: float | None = None
        self._mark = self._sample() if self.enabled else None

    def _sample(self) -> tuple[float, float, float] | None:
        t, b, o = self._clock(), self._busy(), self._own()
        if b is None or o is None:
            return None
        return t, b, o

    def decide(self) -> int:
        """Measure the window since the last decision (if at least ``interval`` long) and
        choose the thread count; returns it (nothing is applied: :meth:`applied`)."""
        if not self.enabled:
            return self.threads
        with self._lock:
            if self._mark is None:  # no counters yet (or they failed): start a window
                self._mark = self._sample()
                return self.threads
            if self._clock() - self._mark[0] < self.interval:
                return self.threads
            now = self._sample()
            if now is None:
                return self.threads
            dt = now[0] - self._mark[0]
            others = max(0.0, (now[1] - self._mark[1]) - (now[2] - self._mark[2])) / dt
            self._mark, self.others = now, others
            n, top, c = self.threads, self.max_threads, self.cpus
            # the CPUs the others leave, with hysteresis around each whole core (DOWN, UP)
            if n > 1 and others > (c - n) + DOWN:
                n = max(1, min(top, c - int(others - DOWN + 1)))
            elif n < top and others < (c - n - 1) + UP:
                n = max(1, min(top, c - max(0, int(others - UP + 1))))
            self.threads = n
            return n

    @contextlib.contextmanager
    def applied(self) -> Iterator[int]:
        """``with governor.applied() as n:``: the block runs on ``n`` threads --
        :meth:`decide`'s choice, never more than the calling thread's current count (that
        count when disabled); that count is back afterwards, exceptions included."""
        before = torch.get_num_threads()
        if not self.enabled:
            yield before
            return
        n = min(self.decide(), before)
        if n != before:
            self._set(n)
        try:
            yield n
        finally:
            if n != before:
                self._set(before)
