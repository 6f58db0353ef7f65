"""What machine this is (for run records and benchmark reports), and the OpenMP policy the
``parta2`` command runs with."""

from __future__ import annotations

import os
import platform
from collections.abc import MutableMapping
from pathlib import Path


def usable_cpus() -> set[int] | None:
    """The CPUs this process may run on (its affinity mask); None where the OS does not say."""
    try:
        return os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return None


def usable_cores() -> int:
    """How many CPUs this process may run on (:func:`usable_cpus`; ``os.cpu_count()`` where
    the mask is unknown)."""
    mask = usable_cpus()
    return len(mask) if mask else (os.cpu_count() or 1)


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo``'s "model name"), or what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``'s first "flags" line; empty where unknown).
    ``cpuinfo``: the text to parse instead of the file (tests)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        if line.startswith(("flags", "Features")):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


#: x86 flags of native bfloat16 dot products: AMX (Intel Sapphire Rapids and later) and
#: AVX512-BF16 (Intel Cooper Lake, AMD Zen 4 and later).
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def has_native_bf16(flags: frozenset[str] | None = None) -> bool:
    """Whether the CPU computes bfloat16 dot products natively (:data:`BF16_FLAGS`). Without
    them oneDNN emulates bf16 convolutions, slower than float32: measured on an AMD EPYC Zen 2
    (AVX2 only) the KITTI RPN in bf16 took longer than in float32 (benchmarks/RESULTS.md)."""
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in BF16_FLAGS)


#: What the ``parta2`` command sets for OpenMP unless the environment already chooses.
OPENMP_DEFAULTS = {"OMP_WAIT_POLICY": "PASSIVE"}
_OPENMP_KEYS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


def apply_openmp_policy(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set passive OpenMP waiting in ``environ`` (default ``os.environ``) unless it sets any
    waiting variable itself; returns what was set. Must run before torch is imported: the
    OpenMP runtime reads it once, when it starts.

    Why: libgomp's default lets an idle thread spin, so beside any other busy process (a
    second run, dataloader workers) a 2-thread op waits for a descheduled spinning partner.
    Measured on a 2-core AMD EPYC (Zen 2) with one busy neighbour, 2 threads: the sparse UNet
    forward 1468 ms with the default vs 853 ms passive (1 thread: 804 ms), ``iou_3d``
    2000x2000 252 vs 93 ms (1 thread: 102 ms); on the quiet machine passive costs 0-11 %
    (UNet forward 533 vs 570 ms, forward+backward 1244 vs 1268 ms; benchmarks/RESULTS.md).
    """
    env = os.environ if environ is None else environ
    if any(k in env for k in _OPENMP_KEYS):
        return {}
    for key, value in OPENMP_DEFAULTS.items():
        env[key] = value
    return dict(OPENMP_DEFAULTS)


# glibc mallopt parameters (malloc.h)
_MALLOPT_CODES = {"M_TRIM_THRESHOLD": -1, "M_MMAP_MAX": -4}
#: What :func:`apply_malloc_policy` asks of glibc: no ``mmap`` for large blocks, and keep up to
#: 1 GiB of freed memory at the top of the heap.
MALLOC_POLICY = {"M_MMAP_MAX": 0, "M_TRIM_THRESHOLD": 1 << 30}
_applied_malloc: dict[str, int] | None = None


def is_glibc() -> bool:
    """Whether this process runs on glibc (whose malloc :func:`apply_malloc_policy` tunes)."""
    try:
        return (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        return False


def _allocator_preloaded(environ: MutableMapping[str, str]) -> bool:
    return any(name in environ.get("LD_PRELOAD", "") for name in ("jemalloc", "tcmalloc", "mimalloc"))


def apply_malloc_policy(environ: MutableMapping[str, str] | None = None, *, mallopt=None) -> dict[str, int]:
    """Make glibc reuse freed large blocks instead of mapping fresh pages for each; returns what
    was set (empty where nothing was: not glibc, or the environment chooses).

    Why: glibc serves every block above 32 MB with a fresh ``mmap`` and unmaps it on free, so
    such a tensor costs a page fault per 4 KiB page each time it is made -- on this project's
    VMs several microseconds each. Training makes several every step (the demo's first
    stage-II FC has 22.5 M weights: its 90 MB gradient, AdamW's temporaries; the KITTI
    config's BEV maps are 18-36 MB). With ``M_MMAP_MAX=0`` they come from the heap, where a
    freed block is reused; the heap keeps up to 1 GiB free at its top (``M_TRIM_THRESHOLD``)
    instead of returning it, so the process's resident memory stays near its peak. What it
    bought: benchmarks/RESULTS.md ("Fresh pages").

    The heap reuses a freed block for a request of the same size once it holds enough of them
    (torch's 64-byte-aligned requests need a little more than the block they freed, so the
    first few repeats of a size still grow the heap); freed memory in the middle of the heap
    is never returned: a KITTI-scale training run peaked 13-18 % higher.

    Called by the ``parta2`` command, ``Detector``, ``train`` and ``evaluate_model``, not by
    ``import parta2``: a process that only imports parta2 keeps its malloc. Left alone when
    ``PARTA2_MALLOC=system`` is set, when the environment sets any glibc ``MALLOC_*``
    tunable or ``GLIBC_TUNABLES``, or when ``LD_PRELOAD`` names jemalloc, tcmalloc or
    mimalloc. Applies once per process (a later call returns what the first set).
    ``mallopt``: the function to call instead of glibc's (tests)."""
    global _applied_malloc
    if mallopt is None and environ is None and _applied_malloc is not None:
        return dict(_applied_malloc)
    env = os.environ if environ is None else environ
    if env.get("PARTA2_MALLOC", "").lower() in ("system", "0", "off"):
        return {}
    if any(k.startswith("MALLOC_") for k in env) or "GLIBC_TUNABLES" in env or _allocator_preloaded(env):
        return {}
    if mallopt is None:
        if not is_glibc():
            return {}
        try:
            import ctypes

            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            return {}
    done = {k: v for k, v in MALLOC_POLICY.items() if mallopt(_MALLOPT_CODES[k], v) == 1}
    if environ is None:
        _applied_malloc = done
    return done
