"""Benchmark: sparse convolutions' two halves side by side on 2 threads, in order, and 1 thread.

    .venv/bin/python benchmarks/bench_side_by_side.py [--rounds 5]
                                                      [--checkpoint CKPT --data DIR [--frames 24]]

``parta2.intra_op.side_by_side`` runs a convolution's two halves (forward: two halves of its
row groups; backward: input and weight gradient) at once, one thread each, when torch has 2
threads. Three modes, alternating round by round in one process, so that a host whose speed
drifts between minutes slows all three alike:

- ``2t side by side``: 2 threads, ``intra_op.SIDE_BY_SIDE = True`` (the default);
- ``2t in order``: 2 threads, the halves one after the other (each op on torch's 2 threads,
  what the engine did before);
- ``1t``: 1 thread.

The network is bench_sparse's UNet on its KITTI-like scan (~18 000 voxels), with float32
and with bf16 GEMMs; figures are median ms of ``--rounds`` rounds after one warm-up:
forward (eval, no grad) and forward + backward (train). With ``--checkpoint`` (a trained
model, e.g. ``parta2 demo``'s ``last.pt``) and ``--data`` (its dataset), also
``Detector.detect`` on the first ``--frames`` val frames, modes alternating frame by frame:
median ms per frame and of its UNet, RPN and stage-II aggregation. The results are the
same bits in every mode (the engine is thread-count independent); only the times differ.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from parta2.machine import apply_malloc_policy, apply_openmp_policy, cpu_name  # noqa: E402

apply_openmp_policy()
apply_malloc_policy()

import bench_sparse  # noqa: E402
import torch  # noqa: E402

from parta2 import intra_op  # noqa: E402
from parta2.sparse import set_gemm_precision  # noqa: E402

MODES = {"2t side by side": (2, True), "2t in order": (2, False), "1t": (1, False)}


def _mode(name: str) -> None:
    threads, together = MODES[name]
    torch.set_num_threads(threads)
    intra_op.SIDE_BY_SIDE = together


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def unet(rounds: int) -> dict:
    """{(precision, mode): (forward ms, forward + backward ms)} for bench_sparse's UNet."""
    torch.manual_seed(0)
    lib = bench_sparse._lib("torch")
    feats, idx = bench_sparse.voxelize(bench_sparse.simulate_scan())
    net = bench_sparse.build_unet(lib)

    def forward():
        net.eval()
        with torch.no_grad():
            return net(lib.tensor(feats, idx))

    point, bev, _ = forward()
    r1, r2 = torch.randn(point.features.shape), torch.randn(bev.features.shape)
    del point, bev

    def step():
        net.train()
        net.zero_grad(set_to_none=True)
        out, bev_out, _ = net(lib.tensor(feats, idx))
        ((out.features * r1).sum() + (bev_out.features * r2).sum()).backward()

    times: dict = {}
    for r in range(rounds + 1):
        for precision in ("float32", "bfloat16"):
            set_gemm_precision(net, precision)
            for name in MODES:
                _mode(name)
                f, fb = _ms(forward), _ms(step)
                if r:  # round 0 warms up
                    times.setdefault((precision, name), []).append((f, fb))
    return {k: tuple(statistics.median(x[i] for x in v) for i in (0, 1))
            for k, v in times.items()}


def detector(checkpoint: str, data: str, frames: int) -> dict:
    """{mode: (frame, UNet, RPN, aggregation) median ms} for ``Detector.detect``."""
    import numpy as np

    from parta2.data.kitti.calibration import read_calib
    from parta2.engine.inference import Detector

    det = Detector.from_checkpoint(checkpoint)
    root = Path(data)
    ids = (root / "ImageSets" / "val.txt").read_text().split()[:frames]
    clouds = [np.fromfile(root / "training" / "velodyne" / f"{i}.bin",
                          dtype=np.float32).reshape(-1, 4) for i in ids]
    calibs = [read_calib(root / "training" / "calib" / f"{i}.txt") for i in ids]
    stamp: dict[str, float] = {}

    def timed(name: str, module: torch.nn.Module) -> None:
        module.register_forward_pre_hook(lambda *a: stamp.__setitem__(name, time.perf_counter()))
        module.register_forward_hook(lambda *a: stamp.__setitem__(
            name, (time.perf_counter() - stamp[name]) * 1e3))

    stages = {"unet": det.model.backbone, "rpn": det.model.rpn,
              "aggregation": det.model.roi_head.aggregation}
    for name, module in stages.items():
        timed(name, module)
    times: dict = {name: [] for name in MODES}
    for warm, batch in ((True, list(zip(clouds, calibs))[:2]), (False, zip(clouds, calibs))):
        for cloud, calib in batch:
            for name in MODES:
                _mode(name)
                t0 = time.perf_counter()
                det.detect(cloud, calib=calib)
                ms = (time.perf_counter() - t0) * 1e3
                if not warm:
                    times[name].append((ms, *(stamp[s] for s in stages)))
    return {name: tuple(statistics.median(x[i] for x in v) for i in range(4))
            for name, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--checkpoint")
    p.add_argument("--data")
    p.add_argument("--frames", type=int, default=24)
    a = p.parse_args(argv)
    if bool(a.checkpoint) != bool(a.data):
        p.error("--checkpoint and --data go together")
    print(f"{cpu_name()}; load average {os.getloadavg()[0]:.2f}; "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '-')}")
    print("UNet of bench_sparse, ms forward / forward + backward, "
          f"medians of {a.rounds} alternating rounds")
    res = unet(a.rounds)
    for precision in ("float32", "bfloat16"):
        cells = "  ".join(f"{name}: {res[(precision, name)][0]:.0f} / {res[(precision, name)][1]:.0f}"
                          for name in MODES)
        print(f"  {precision:9s} {cells}")
    if a.checkpoint:
        print(f"Detector.detect, {a.frames} val frames alternating, median ms per frame "
              "(UNet, RPN, aggregation)")
        for name, (frame, *parts) in detector(a.checkpoint, a.data, a.frames).items():
            print(f"  {name:16s} {frame:.0f} ({', '.join(f'{x:.0f}' for x in parts)})")
    print(f"load average after {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
