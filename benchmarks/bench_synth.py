"""Benchmark of the simulated LiDAR world (``parta2.data.synthetic``, issue 5).

Figures: frames/s of ``simulate_frame`` (in memory: scene, 133 k-ray sweep, labels) and
of ``generate_dataset`` (plus writing velodyne/label/calib files; and with image_2
PNGs), each as wall-clock and as CPU time of this process (the CPU figure is what an
otherwise idle core gives; wall-clock on a shared machine depends on the load). Per-frame
statistics of the same frames: points (all / in the camera view), labels by class,
difficulty and occlusion shares, DontCare regions. Target (issue 5): >= 3 frames/s for
``generate_dataset`` on the 2-core CPU.

Usage: ``python benchmarks/bench_synth.py [--frames 30] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

import numpy as np

from parta2.data.synthetic import difficulty, generate_dataset, simulate_frame

FRAMES = 30
TARGET_FPS = 3.0


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _in_view(frame) -> int:
    front = frame.points[frame.points[:, 0] > 0, :3].astype(np.float64)
    uv, depth = frame.calib.lidar_to_image(front)
    h, w = frame.image_size
    return int(((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
                & (uv[:, 1] < h)).sum())


def frame_stats(frames) -> dict:
    points = np.array([len(f.points) for f in frames])
    view = np.array([_in_view(f) for f in frames])
    labels = np.array([len(f.labelled) for f in frames])
    by_class = collections.Counter(o.type for f in frames for o in f.labelled)
    dontcare = sum(len(f.objects) - len(f.labelled) for f in frames)
    main_classes = ("Car", "Pedestrian", "Cyclist")
    evaluated = [o for f in frames for o in f.labelled if o.type in main_classes]
    diff = collections.Counter(difficulty(o) for o in evaluated)
    occ = collections.Counter(o.occluded for f in frames for o in f.labelled)
    n_lab = max(int(labels.sum()), 1)
    zero = sum(int((f.num_points == 0).sum()) for f in frames)
    n = len(frames)
    out = {
        "points per frame (mean)": round(float(points.mean())),
        "points per frame (min-max)": f"{points.min()}-{points.max()}",
        "points in camera view per frame": round(float(view.mean())),
        "labels per frame (mean)": round(float(labels.mean()), 2),
        "labels per frame (min-max)": f"{labels.min()}-{labels.max()}",
        "DontCare per frame": round(dontcare / n, 2),
    }
    for cls in ("Car", "Pedestrian", "Cyclist", "Van", "Truck"):
        out[f"{cls} per frame"] = round(by_class[cls] / n, 2)
    n_ev = max(len(evaluated), 1)
    for level, name in ((0, "easy"), (1, "moderate only"), (2, "hard only"), (-1, "none")):
        out[f"Car/Ped/Cyc share {name}"] = round(diff[level] / n_ev, 3)
    for level in (0, 1, 2):
        out[f"occlusion {level} share"] = round(occ[level] / n_lab, 3)
    out["labels with 0 points share"] = round(zero / n_lab, 4)
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=FRAMES)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    n = args.frames
    simulate_frame(args.seed, 10_000)  # warm-up (imports, ray tables)

    frames, sim_wall, sim_cpu = _timed(lambda: [simulate_frame(args.seed, i) for i in range(n)])
    with tempfile.TemporaryDirectory() as tmp:
        _, gen_wall, gen_cpu = _timed(lambda: generate_dataset(
            Path(tmp) / "a", frames=n, seed=args.seed, progress=False))
        m = max(n // 3, 1)
        _, img_wall, img_cpu = _timed(lambda: generate_dataset(
            Path(tmp) / "b", frames=m, seed=args.seed, images=True, progress=False))
    stats = frame_stats(frames)
    result = {
        "frames": n,
        "simulate_frame frames/s (wall)": round(n / sim_wall, 2),
        "simulate_frame frames/s (CPU time)": round(n / sim_cpu, 2),
        "generate_dataset frames/s (wall)": round(n / gen_wall, 2),
        "generate_dataset frames/s (CPU time)": round(n / gen_cpu, 2),
        "generate_dataset --images frames/s (wall)": round(m / img_wall, 2),
        "generate_dataset --images frames/s (CPU time)": round(m / img_cpu, 2),
        "100-frame dataset (s, wall)": round(100 * gen_wall / n, 1),
        **stats,
    }
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:<{width}}  {v}")
    fps = result["generate_dataset frames/s (wall)"]
    print(f"target >= {TARGET_FPS:.0f} frames/s (generate_dataset, wall): "
          f"{'met' if fps >= TARGET_FPS else 'NOT met'} (CPU-time figure "
          f"{result['generate_dataset frames/s (CPU time)']}: the machine may be shared)")
    return result


if __name__ == "__main__":
    main()
