"""Benchmark: the thread policy of the default settings, quiet and beside a busy neighbour.

    .venv/bin/python benchmarks/bench_threads.py [--rounds 3] [--frames 5] [--json OUT]
                                                 [--gemm float32|bfloat16]

Workload: bench_sparse's Part-A² UNet (~18 000 voxels of a simulated KITTI-like scan), one
"frame" = a forward (eval, ``no_grad``) or a forward + backward (train mode), as a
``Detector`` or the training loop runs them. Policies, each in its own child process with
passive OpenMP waiting (what the ``parta2`` command runs with):

* ``1 thread`` and ``2 threads``: fixed ``torch.set_num_threads``;
* ``governed``: 2 threads under :class:`parta2.engine.threads.ThreadGovernor` (each frame
  in ``governor.applied()``, as ``Detector.detect`` and ``train.adaptive_threads`` do):
  the parta2 default.

Loads: ``quiet`` (nothing else started) and ``busy`` (one neighbour process spinning a
core in pure Python for the whole child run: a second training or a dataloader worker
stands for the same). Every (load, policy) pair runs once per round, rounds interleaved,
so that the host's drift falls on all alike; each figure is the median over rounds of the
child's median ms per frame (after 3 warm-up frames, which also give the governor its
first window). The governed rows give the share of frames it ran on 1 thread.
``--gemm bfloat16``: the convolutions with bf16 GEMMs (``set_gemm_precision``), which run on
one thread whatever torch's count (``parta2.sparse.functional.BF16_THREADS``), and a fourth
policy, ``2t, bf16 on 2``: 2 fixed threads with that cap lifted and the halves one after the
other (``intra_op.SIDE_BY_SIDE = False``): every op on 2 threads, the engine before both.
``main()`` returns the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

POLICIES = ("1 thread", "2 threads", "governed")
UNCAPPED = "2t, bf16 on 2"
LOADS = ("quiet", "busy")
SPIN = "import time\nt = time.time()\nwhile time.time() - t < {s}: pass\n"


def child(policy: str, frames: int, backward: bool, gemm: str = "float32") -> dict:
    import torch
    from bench_sparse import _lib, build_unet, simulate_scan, voxelize

    import parta2.sparse.functional as sparse_functional
    from parta2 import intra_op
    from parta2.engine.threads import ThreadGovernor
    from parta2.sparse import set_gemm_precision

    torch.set_num_threads(1 if policy == "1 thread" else 2)
    if policy == UNCAPPED:
        sparse_functional.BF16_THREADS = None
        intra_op.SIDE_BY_SIDE = False
    torch.manual_seed(0)
    lib = _lib("torch")
    feats, idx = voxelize(simulate_scan())
    net = build_unet(lib)
    set_gemm_precision(net, gemm)
    governor = ThreadGovernor(enabled=policy == "governed")

    def frame():
        if backward:
            net.train()
            net.zero_grad(set_to_none=True)
            out, bev, _ = net(lib.tensor(feats, idx))
            (out.features.sum() + bev.features.sum()).backward()
        else:
            net.eval()
            with torch.no_grad():
                net(lib.tensor(feats, idx))

    times, used = [], []
    for i in range(frames + 3):
        with governor.applied() as n:
            t0 = time.perf_counter()
            frame()
            dt = time.perf_counter() - t0
        if i >= 3:
            times.append(dt * 1000)
            used.append(n)
    return {"ms": statistics.median(times), "one_thread_share": used.count(1) / len(used)}


def run_child(policy: str, load: str, frames: int, backward: bool, gemm: str = "float32") -> dict:
    from parta2.machine import apply_openmp_policy

    env = dict(os.environ)
    apply_openmp_policy(env)
    env.pop("OMP_NUM_THREADS", None)
    cmd = [sys.executable, __file__, "--child", policy, "--frames", str(frames), "--gemm", gemm]
    if backward:
        cmd.append("--backward")
    spinner = None
    if load == "busy":
        spinner = subprocess.Popen([sys.executable, "-c", SPIN.format(s=3600)])
        time.sleep(0.5)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"child {policy}/{load} failed: {proc.stderr.strip()[-500:]}")
    return json.loads(lines[-1])


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--gemm", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--child", choices=POLICIES + (UNCAPPED,), help=argparse.SUPPRESS)
    p.add_argument("--backward", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.frames, args.backward, args.gemm)), flush=True)
        return {}
    policies = POLICIES + ((UNCAPPED,) if args.gemm == "bfloat16" else ())
    from parta2.machine import cpu_name

    print(f"CPU: {cpu_name()}; {os.cpu_count()} CPUs; load average before "
          f"{os.getloadavg()[0]:.2f}; {args.rounds} rounds x {args.frames} frames", flush=True)
    runs: dict[tuple[str, str, str], list[dict]] = {}
    for _ in range(args.rounds):
        for kind in ("forward", "fwd+bwd"):
            for load in LOADS:
                for policy in policies:
                    r = run_child(policy, load, args.frames, kind == "fwd+bwd", args.gemm)
                    runs.setdefault((kind, load, policy), []).append(r)
    out: dict = {}
    print(f"{'ms per frame':14s} {'load':6s} " + " ".join(f"{p:>10s}" for p in policies)
          + "   governed on 1 thread   (rounds: " + " | ".join(policies) + ")")
    for kind in ("forward", "fwd+bwd"):
        for load in LOADS:
            row, each = [], []
            for policy in policies:
                rs = runs[(kind, load, policy)]
                ms = statistics.median(r["ms"] for r in rs)
                out[f"{kind}/{load}/{policy}/ms"] = ms
                out[f"{kind}/{load}/{policy}/rounds_ms"] = [r["ms"] for r in rs]
                row.append(ms)
                each.append("/".join(f"{r['ms']:.0f}" for r in rs))
            share = statistics.mean(r["one_thread_share"] for r in runs[(kind, load, "governed")])
            out[f"{kind}/{load}/governed/one_thread_share"] = share
            print(f"{kind:14s} {load:6s} " + " ".join(f"{v:10.0f}" for v in row)
                  + f"   {share:>5.0%}   ({' | '.join(each)})")
    print(f"load average after {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
