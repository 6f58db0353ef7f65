"""Benchmark: seconds per training frame of the demo config, by processes x threads and GEMM precision.

    .venv/bin/python benchmarks/bench_train_layout.py [--frames 44] [--layouts 1x2 2x1]
                                                      [--gemm float32 bfloat16] [--data DIR]
                                                      [--json OUT]

Data: a synthetic dataset as ``parta2 demo`` writes it (seed 0, the demo config's label
range, a Car GT database), ``--frames`` frames of which 1/11 are val, in a temporary folder
(or ``--data``: an existing one, its train split). Model: ``configs/parta2_car_synth_demo.yaml``
with ``model.sparse_gemm`` set per run.

A layout ``PxT`` is P training processes of T intra-op threads each:
``parta2.engine.launch.train_processes`` for P > 1 (what ``parta2 demo`` runs, one frame
per process per step, gradients averaged), ``parta2.engine.train.train`` in this process
with ``torch.set_num_threads(T)`` for P = 1. Each run is one epoch over the train split
(``train.log_every=4``); the figure is the median wall time per step of the logged
intervals after the first (which holds the start-up and the first steps' kernel
compilation) divided by the frames per step (P). The 1-minute load average before and
after each run is recorded: run it on a quiet machine, or say how busy it was.
``main()`` returns ``{"<gemm>/<layout>/s_per_frame": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from parta2.machine import apply_openmp_policy, cpu_flags, cpu_name  # noqa: E402

apply_openmp_policy()  # before torch starts OpenMP: what the parta2 command runs with

import torch  # noqa: E402

from parta2.data.database import build_database  # noqa: E402
from parta2.data.synthetic import generate_dataset  # noqa: E402
from parta2.engine.config import load_config  # noqa: E402
from parta2.engine.launch import train_processes  # noqa: E402
from parta2.engine.train import train  # noqa: E402
from parta2.sparse.backend import GEMM_PRECISIONS  # noqa: E402

CONFIG = ROOT / "configs" / "parta2_car_synth_demo.yaml"


def _layout(text: str) -> tuple[int, int]:
    p, t = text.lower().split("x")
    return int(p), int(t)


def _dataset(root: Path, frames: int) -> None:
    cfg = load_config(CONFIG)
    pcr = cfg.data.point_cloud_range
    generate_dataset(root, frames=frames, seed=0, val_fraction=1 / 11, progress=False,
                     label_range=(pcr[0], pcr[1], pcr[3], pcr[4]))
    build_database(root, split="train", classes=cfg.class_names, progress=False)


def run_one(data: Path, run: Path, procs: int, threads: int, gemm: str) -> dict:
    cfg = load_config(CONFIG, ["train.epochs=1", "train.log_every=4", "train.plot=false",
                               "train.precise_bn_batches=0", f"model.sparse_gemm={gemm}"])
    load = os.getloadavg()[0]
    start = time.perf_counter()
    if procs > 1:
        train_processes(cfg, data, run, nprocs=procs, threads=threads, progress=False)
    else:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            train(cfg, data, run, device="cpu", progress=False)
        finally:
            torch.set_num_threads(before)
    wall = time.perf_counter() - start
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    per_step = [r["sec_per_step"] for r in rows if r.get("kind") == "train"][1:]
    if not per_step:
        raise SystemExit(f"{run}: too few steps to time; pass more --frames")
    return {"s_per_frame": statistics.median(per_step) / procs,
            "s_per_step": statistics.median(per_step), "intervals": len(per_step),
            "wall_s": wall, "load_before": load, "load_after": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=44)
    p.add_argument("--layouts", nargs="+", default=["1x2", "2x1"])
    p.add_argument("--gemm", nargs="+", default=["float32", "bfloat16"],
                   choices=GEMM_PRECISIONS)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    flags = cpu_flags()
    print(f"CPU: {cpu_name()}; bf16: {'amx' if 'amx_bf16' in flags else ''}"
          f"{'avx512_bf16' if 'avx512_bf16' in flags else ''} cores {os.cpu_count()}; "
          f"torch {torch.__version__}", flush=True)
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-train-layout-") as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "data"
            t0 = time.perf_counter()
            _dataset(data, args.frames)
            print(f"dataset: {args.frames} frames in {time.perf_counter() - t0:.0f} s", flush=True)
        for gemm in args.gemm:
            for layout in args.layouts:
                procs, threads = _layout(layout)
                r = run_one(data, Path(tmp) / f"run-{gemm}-{layout}", procs, threads, gemm)
                print(f"{gemm:9s} {procs} proc x {threads} thr: {r['s_per_frame']:.3f} s/frame "
                      f"({r['s_per_step']:.3f} s/step, {r['intervals']} intervals; run "
                      f"{r['wall_s']:.0f} s; load {r['load_before']:.2f} -> "
                      f"{r['load_after']:.2f})", flush=True)
                for k, v in r.items():
                    out[f"{gemm}/{layout}/{k}"] = v
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
