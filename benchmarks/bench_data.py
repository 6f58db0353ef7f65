"""Throughput of the training data pipeline (issue 6): frames/s with 2 DataLoader workers.

One training sample = read velodyne/label/calib -> camera-FOV crop -> GT sampling
(Car 20, Pedestrian 15, Cyclist 15) -> flip / rotation / scaling -> range crop ->
point shuffle -> voxelise (16 000 voxels max) -> collate into a ``Batch``. The data
set is the synthetic 64-beam world (``parta2 synth``) with its GT database built,
written to a temporary folder (or ``--root`` for an existing one). Figures: frames/s
through ``make_dataloader`` with 2 workers (median of 3 passes over the training
split after a warm-up batch; target >= 20 frames/s), the same in the main process,
and a per-stage breakdown in ms per frame (main process, median over frames).

Usage: ``python benchmarks/bench_data.py [--frames 24] [--workers 2] [--root DIR]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from parta2.data.augment import augment_frame
from parta2.data.config import DataConfig
from parta2.data.database import build_database
from parta2.data.dataset import KittiDataset, make_dataloader
from parta2.data.pipeline import collate, crop_frame

TARGET_FPS = 20.0


def _prepare(root: Path | None, frames: int, tmp: Path) -> Path:
    if root is not None:
        if not (root / "gt_database").is_dir():
            build_database(root, progress=False)
        return root
    from parta2.data.synthetic import generate_dataset

    root = tmp / "synth"
    generate_dataset(root, frames=frames, seed=0, val_fraction=0.25, progress=False)
    build_database(root, progress=False)
    return root


def _loader_fps(ds: KittiDataset, cfg: DataConfig, workers: int, batch_size: int,
                passes: int) -> float:
    loader = make_dataloader(ds, cfg, batch_size, shuffle=True, num_workers=workers, seed=0)
    it = iter(loader)
    next(it)  # warm-up: worker start-up, page cache
    del it
    rates = []
    for p in range(passes):
        ds.set_epoch(p + 1)
        start = time.perf_counter()
        n = sum(b.batch_size for b in loader)
        rates.append(n / (time.perf_counter() - start))
    return statistics.median(rates)


def _stages(ds: KittiDataset, cfg: DataConfig) -> dict[str, float]:
    """Median ms per frame of each stage of ``KittiDataset.get_frame`` + collate (main process)."""
    from parta2.data.pipeline import box_owner

    names = ("load", "gt_sampling", "augment", "crop+shuffle", "count", "voxelize+collate")
    times: dict[str, list[float]] = {k: [] for k in names}
    for i in range(len(ds)):
        rng = ds.sample_rng(i)
        t = [time.perf_counter()]
        frame, obstacles = ds._load(i)
        t.append(time.perf_counter())
        frame = ds.sampler.sample(frame, rng, obstacles) if ds.sampler else frame
        t.append(time.perf_counter())
        frame = augment_frame(frame, cfg.augment, rng)
        t.append(time.perf_counter())
        frame = crop_frame(frame, cfg, True)
        frame.points = frame.points[rng.permutation(len(frame.points))]
        t.append(time.perf_counter())
        box_owner(frame.points, frame.gt_boxes)
        t.append(time.perf_counter())
        collate([frame], cfg, True, torch.Generator().manual_seed(i))
        t.append(time.perf_counter())
        for k, a, b in zip(names, t[:-1], t[1:]):
            times[k].append(b - a)
    return {f"{k} ms/frame": 1000 * statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="synthetic frames to generate")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--root", type=Path, default=None, help="existing KITTI-layout dataset")
    args = ap.parse_args(argv if argv is not None else [])
    torch.set_num_threads(1)
    cfg = DataConfig()
    with tempfile.TemporaryDirectory() as tmp:
        root = _prepare(args.root, args.frames, Path(tmp))
        ds = KittiDataset(root, "train", None, cfg, training=True)
        sample = ds[0]
        raw = ds.load_frame(0)
        pool = ds.sampler.pool_sizes() if ds.sampler else {}
        fps_workers = _loader_fps(ds, cfg, args.workers, args.batch_size, args.passes)
        fps_main = _loader_fps(ds, cfg, 0, args.batch_size, 1)
        stages = _stages(ds, cfg)
        batch = collate([sample], cfg, True, torch.Generator().manual_seed(0))
    result = {
        "frames/s (2 workers)" if args.workers == 2 else f"frames/s ({args.workers} workers)":
            round(fps_workers, 2),
        "frames/s (main process)": round(fps_main, 2),
        "target frames/s": TARGET_FPS,
        "meets target": fps_workers >= TARGET_FPS,
        "train frames": len(ds),
        "points per frame (FOV)": int(len(raw.points)),
        "GT boxes per sample (after sampling)": int(len(sample.gt_boxes)),
        "voxels per sample": int(batch.voxel_coords.shape[0]),
        "database objects (usable)": sum(pool.values()),
        **{k: round(v, 2) for k, v in stages.items()},
    }
    for k, v in result.items():
        print(f"{k}: {v}")
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
