"""Where the sparse UNet's time goes: rulebook, gather, GEMM, scatter, the rest.

    .venv/bin/python benchmarks/profile_sparse.py [--threads 1 2] [--runs 3] [--gemm bfloat16]

The network and input of ``bench_sparse.py`` (OpenPCDet's UNetV2 on a simulated ~18k-voxel
KITTI-like scan), parta2's sparse engine. Each forward (eval, no grad) and forward + backward
(train) runs under ``torch.profiler``; every aten op's self CPU time is put in one bucket:

* ``rulebook``: anything run inside building a rulebook (``subm_rulebook``, ``conv_rulebook``:
  site hashing, sorting, neighbour search) or its scatter matrices / neighbour tables;
* ``gather``: ``index_select`` (the pairs' input rows, the kernel slices);
* ``gemm``: ``mm`` / ``bmm`` / ``baddbmm`` (the per-offset products, the centre offset);
* ``scatter``: the sparse 0/1 matrix products (``addmm``: outputs, input gradients),
  ``index_add_`` / ``index_fill_`` (weight-gradient reduction, padding);
* ``cast``: ``aten::to`` / ``_to_copy`` / ``copy_``: with ``--gemm bfloat16`` mostly the
  features and weights to bf16 and the products back, in float32 the few plain copies;
* ``other``: BatchNorm, ReLU, concatenation, copies, allocation, Python and autograd
  overhead.

Shares are of the summed self time (with 2 threads the ops' own parallel parts overlap,
so the sum can exceed the wall time). Medians over ``--runs`` profiled runs after one
warm-up. The OpenMP policy of the ``parta2`` command is applied first.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

from parta2.machine import apply_openmp_policy, cpu_name

apply_openmp_policy()

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_sparse  # noqa: E402

import parta2.sparse.modules as sparse_modules  # noqa: E402
from parta2.sparse.backend import GEMM_PRECISIONS, set_gemm_precision  # noqa: E402
from parta2.sparse.rulebook import Rulebook  # noqa: E402

BUCKETS = ("rulebook", "gather", "gemm", "scatter", "cast", "other")
_GEMM = {"aten::mm", "aten::bmm", "aten::baddbmm"}
# the sparse CSR product ``out.addmm_(S, y)`` is recorded as aten::addmm (the dense engine
# uses mm/bmm only: no reduction here exceeds MAX_REDUCTION)
_SCATTER = {"aten::addmm", "aten::addmm_", "aten::index_add_", "aten::index_fill_",
            "aten::scatter_add_"}
_CAST = {"aten::to", "aten::_to_copy", "aten::copy_"}
_LABEL = "parta2.rulebook"


def _labelled(fn):
    def wrapped(*args, **kwargs):
        with torch.profiler.record_function(_LABEL):
            return fn(*args, **kwargs)
    return wrapped


def _instrument() -> None:
    sparse_modules.subm_rulebook = _labelled(sparse_modules.subm_rulebook)
    sparse_modules.conv_rulebook = _labelled(sparse_modules.conv_rulebook)
    Rulebook.scatter_matrices = _labelled(Rulebook.scatter_matrices)
    Rulebook.neighbour_table = _labelled(Rulebook.neighbour_table)


def _bucket(event) -> str:
    if event.name == _LABEL:
        return "rulebook"
    parent = event.cpu_parent
    while parent is not None:
        if parent.name == _LABEL:
            return "rulebook"
        parent = parent.cpu_parent
    if event.name == "aten::index_select":
        return "gather"
    if event.name in _GEMM:
        return "gemm"
    if event.name in _SCATTER:
        return "scatter"
    if event.name in _CAST:
        return "cast"
    return "other"


def _profile(fn) -> tuple[float, dict[str, float]]:
    """(wall ms, self CPU ms per bucket) of one call of ``fn``."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        fn()
        wall = (time.perf_counter() - t0) * 1e3
    shares: dict[str, float] = defaultdict(float)
    for ev in prof.events():  # self times partition the profiled CPU time
        shares[_bucket(ev)] += ev.self_cpu_time_total / 1e3
    return wall, shares


def profile(threads: int, runs: int, gemm: str = "float32") -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    lib = bench_sparse._lib("torch")
    feats, idx = bench_sparse.voxelize(bench_sparse.simulate_scan())
    net = bench_sparse.build_unet(lib)
    set_gemm_precision(net, gemm)
    r1 = r2 = None

    def forward():
        with torch.no_grad():
            return net(lib.tensor(feats, idx))

    def step():
        net.zero_grad(set_to_none=True)
        out, bev, _ = net(lib.tensor(feats, idx))
        ((out.features * r1).sum() + (bev.features * r2).sum()).backward()

    result = {"threads": threads, "gemm": gemm, "voxels": int(idx.shape[0])}
    net.eval()
    u1, bev, _ = forward()
    g = torch.Generator().manual_seed(1)
    r1, r2 = torch.randn(u1.features.shape, generator=g), torch.randn(bev.features.shape, generator=g)
    for name, fn, mode in (("forward", forward, net.eval), ("fwd_bwd", step, net.train)):
        mode()
        fn()  # warm-up
        walls, per = [], defaultdict(list)
        for _ in range(runs):
            wall, shares = _profile(fn)
            walls.append(wall)
            for b in BUCKETS:
                per[b].append(shares.get(b, 0.0))
        result[name] = {"wall_ms": statistics.median(walls),
                        **{b: statistics.median(v) for b, v in per.items()}}
    return result


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--gemm", choices=GEMM_PRECISIONS, default="float32",
                    help="the convolutions' GEMM precision (model.sparse_gemm)")
    args = ap.parse_args(argv)
    _instrument()
    print(f"sparse UNet profile, {cpu_name()}, torch {torch.__version__}, {args.gemm} GEMMs")
    print("threads  pass     wall ms (profiled)  " + "  ".join(f"{b:>9s}" for b in BUCKETS)
          + "   (self CPU ms, share of their sum)")
    out = {}
    for t in args.threads:
        r = out[t] = profile(t, args.runs, args.gemm)
        for name in ("forward", "fwd_bwd"):
            f = r[name]
            total = sum(f[b] for b in BUCKETS) or 1.0
            cells = "  ".join(f"{f[b]:5.0f} {100 * f[b] / total:2.0f}%" for b in BUCKETS)
            print(f"{t:7d}  {name:8s} {f['wall_ms']:18.0f}  {cells}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
