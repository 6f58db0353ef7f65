"""Benchmark: stage II's first FC on the occupied cells against the dense GEMM.

    .venv/bin/python benchmarks/bench_flatten_linear.py [--rois 64 100] [--occupancy 0.14]
                                                        [--threads 1 2] [--runs 7]
                                                        [--checkpoint CKPT --data DIR [--steps 8]]

``parta2.sparse.SparseFlattenLinear`` on R RoI volumes of 7³ cells with the given share of
occupied cells (uniformly random; a trained demo model has about 14 %), C = 256 channels ->
F = 256 (the demo config) and C = 128 -> F = 512 (the KITTI configs), each with the site
path (``sites=True``, what a CPU runs) and the dense GEMM of the same weight
(``sites=False``: the work the earlier ``nn.Linear`` after ``dense()`` did). Figures: median
ms of ``--runs`` after one warm-up, for the forward without grad (inference) and forward +
backward (training, input and weight gradients). glibc's malloc policy of the ``parta2``
command is applied first (``parta2.machine.apply_malloc_policy``): without it every
90 MB weight gradient is fresh pages.

With ``--checkpoint`` (a demo-config checkpoint, e.g. ``parta2 demo``'s ``last.pt``) and
``--data`` (its dataset): whole training steps of the demo config (bf16 sparse GEMMs as
``parta2 demo`` trains, one process of 1 thread, AdamW), the layer switched between the two
paths for alternate steps on the same ``--steps`` batches after one warm-up step each;
median ms per step.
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

from parta2.machine import apply_malloc_policy, apply_openmp_policy, cpu_name  # noqa: E402

apply_openmp_policy()
apply_malloc_policy()

import torch  # noqa: E402

from parta2.sparse import SparseTensor, sparse_flatten_linear  # noqa: E402

SHAPES = {"demo": (256, 256), "kitti": (128, 512)}  # (C, F)


def _volumes(rois: int, occupancy: float, channels: int, seed: int = 0) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(rois, 343, generator=g) < occupancy
    roi, cell = occ.nonzero().unbind(1)
    idx = torch.stack([roi, cell // 49, cell // 7 % 7, cell % 7], 1).int()
    return SparseTensor(torch.randn(len(roi), channels, generator=g), idx, (7, 7, 7), rois)


def _median_ms(fn, runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _time_layer(x: SparseTensor, w: torch.Tensor, g: torch.Tensor, sites: bool,
                runs: int) -> tuple[float, float]:
    """(forward ms without grad, forward + backward ms) of one path."""
    def fwd():
        with torch.no_grad():
            sparse_flatten_linear(x, w, None, sites=sites)

    def fwd_bwd():
        feats = x.features.clone().requires_grad_(True)
        sparse_flatten_linear(x.replace_feature(feats), w, None, sites=sites).backward(g)
        w.grad = None

    return _median_ms(fwd, runs), _median_ms(fwd_bwd, runs)


def training_steps(checkpoint: str, data: str, steps: int) -> dict:
    from parta2.engine.build import default_components
    from parta2.engine.checkpoint import load_checkpoint, load_model_state
    from parta2.engine.config import load_config
    from parta2.engine.train import build_optimizer
    from parta2.sparse import SparseFlattenLinear

    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "parta2_car_synth_demo.yaml", ["model.sparse_gemm=bfloat16"])
    parts = default_components()
    torch.manual_seed(0)
    model = parts.build_model(cfg)
    load_model_state(model, load_checkpoint(checkpoint, for_inference=True), source=checkpoint)
    model.train()
    optimizer = build_optimizer(model, cfg.train)
    loader = iter(parts.make_loader(parts.build_dataset(cfg, Path(data), "train", True), cfg, 1, 0))
    batches = [next(loader) for _ in range(steps)]
    layer = next(m for m in model.modules() if isinstance(m, SparseFlattenLinear))

    def step(batch, sites: bool) -> float:
        layer.sites = sites
        t0 = time.perf_counter()
        model(batch).total.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return (time.perf_counter() - t0) * 1e3

    for sites in (True, False):
        step(batches[0], sites)
    times: dict[bool, list[float]] = {True: [], False: []}
    for i, batch in enumerate(batches):
        for sites in ((True, False) if i % 2 else (False, True)):
            torch.manual_seed(i)
            times[sites].append(step(batch, sites))
    out = {"step_sites_ms": statistics.median(times[True]), "step_dense_ms": statistics.median(times[False])}
    print(f"demo training step, 1 thread, {steps} batches: sites {out['step_sites_ms']:.1f} ms, "
          f"dense {out['step_dense_ms']:.1f} ms ({out['step_sites_ms'] / out['step_dense_ms'] - 1:+.1%})")
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rois", type=int, nargs="+", default=[64, 100])
    ap.add_argument("--occupancy", type=float, default=0.14)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--checkpoint", help="a demo-config checkpoint: time whole training steps")
    ap.add_argument("--data", help="its dataset (with --checkpoint)")
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args(argv)
    print(f"# {cpu_name()}, load average {os.getloadavg()[0]:.2f}, occupancy {args.occupancy}")
    if args.checkpoint:
        if not args.data:
            ap.error("--checkpoint needs --data")
        return training_steps(args.checkpoint, args.data, args.steps)
    out: dict = {}
    for name, (c, f) in SHAPES.items():
        w = (torch.randn(343, c, f) * 0.01).requires_grad_(True)
        for r in args.rois:
            x = _volumes(r, args.occupancy, c)
            g = torch.randn(r, f)
            for threads in args.threads:
                torch.set_num_threads(threads)
                row = {}
                for sites in (True, False):
                    kind = "sites" if sites else "dense"
                    row[f"{kind}_fwd"], row[f"{kind}_fwd_bwd"] = _time_layer(x, w, g, sites, args.runs)
                key = f"{name}_R{r}_t{threads}"
                print(f"{key}: {x.features.shape[0]} sites; forward sites {row['sites_fwd']:.1f} / "
                      f"dense {row['dense_fwd']:.1f} ms; fwd+bwd sites {row['sites_fwd_bwd']:.1f} / "
                      f"dense {row['dense_fwd_bwd']:.1f} ms")
                out.update({f"{key}_{k}_ms": round(v, 2) for k, v in row.items()})
    return out


if __name__ == "__main__":
    main()
