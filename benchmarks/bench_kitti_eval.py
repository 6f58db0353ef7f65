"""Benchmark of the KITTI metric (``parta2.eval.kitti``) at KITTI-val size.

3 769 frames, about 8 GT objects (Car, Pedestrian, Cyclist, some Van /
Person_sitting / DontCare) and about 40 scored detections per frame: noisy
true positives (some duplicated), plus false positives of the three classes
spread over the field of view. 2D boxes are the projections of the 3D boxes
through a KITTI-like calibration, so heights (difficulties) are realistic.

Figures (median of ``--repeat`` runs after one warm-up): ``evaluate_folders``
end to end (reading 2 x 3 769 text files + the metric, all classes, bbox /
BEV / 3D / AOS, R11 + R40, strict + relaxed), and ``evaluate`` alone on
in-memory annotations. Target (issue 3): < 20 s on the 2-core CPU; the
official C++ devkit needs ~216 s for such a case on that machine.

Usage: ``python benchmarks/bench_kitti_eval.py [--frames 3769] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from parta2.data.kitti import Calibration, KittiObject, write_label
from parta2.eval.kitti import evaluate, evaluate_folders, format_table

FRAMES = 3769
TARGET_S = 20.0
_SIZES = {"Car": (1.53, 1.63, 3.88), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.76, 0.66, 0.84),
          "Person_sitting": (1.27, 0.59, 0.8), "Cyclist": (1.74, 0.6, 1.76)}
_GT_MIX = (["Car"] * 50 + ["Pedestrian"] * 18 + ["Cyclist"] * 8 + ["Van"] * 5
           + ["Person_sitting"] * 1)


def _image_box(calib: Calibration, loc, dims, ry) -> np.ndarray:
    """2D box (4,) of a camera box (bottom centre ``loc``, ``h w l``, ``ry``), clipped."""
    h, w, l = dims
    cx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    cz = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    cy = np.array([0, 0, 0, 0, -h, -h, -h, -h])
    c, s = np.cos(ry), np.sin(ry)
    corners = np.stack([c * cx + s * cz + loc[0], cy + loc[1], -s * cx + c * cz + loc[2]], 1)
    return calib.boxes_to_image(corners[None], image_size=(375, 1242))[0]


def make_case(frames: int = FRAMES, seed: int = 0):
    """(gt_annos, det_annos): per frame lists of KittiObject (GT ~8, detections ~40)."""
    rng = np.random.default_rng(seed)
    calib = Calibration.typical()
    gts, dets = [], []

    def obj(cls, loc, dims, ry, score=None, trunc=0.0, occ=0):
        box = _image_box(calib, loc, dims, ry)
        alpha = ry - np.arctan2(loc[0], loc[2])
        return KittiObject(cls, trunc, occ, alpha, box, dims, loc, ry, score)

    for _ in range(frames):
        g, d = [], []
        for _ in range(rng.integers(4, 13)):
            cls = _GT_MIX[rng.integers(len(_GT_MIX))]
            z = rng.uniform(5, 60)
            loc = np.array([rng.uniform(-0.6, 0.6) * z, 1.65 + rng.normal(0, 0.1), z])
            dims = np.array(_SIZES[cls]) * rng.uniform(0.9, 1.1, 3)
            ry = rng.uniform(-np.pi, np.pi)
            g.append(obj(cls, loc, dims, ry, trunc=float(rng.choice([0, 0, 0.2, 0.4])),
                         occ=int(rng.integers(0, 3))))
            if cls in ("Van", "Person_sitting") or rng.random() > 0.9:
                continue
            for dup in range(1 + (rng.random() < 0.3)):
                sigma = 0.15 if cls == "Car" else 0.08
                dl = loc + np.array([rng.normal(0, sigma), rng.normal(0, 0.05), rng.normal(0, sigma)])
                dd = dims * rng.uniform(0.93, 1.07, 3)
                score = rng.uniform(0.4, 1.0) * (0.6 if dup else 1.0)
                d.append(obj(cls, dl, dd, ry + rng.normal(0, 0.1), score=score))
        if rng.random() < 0.5:
            g.append(KittiObject("DontCare", -1, -1, -10, [rng.uniform(0, 1000), 170, 1240, 220]))
        while len(d) < 40:
            cls = ("Car", "Pedestrian", "Cyclist")[rng.integers(3)]
            z = rng.uniform(5, 70)
            loc = np.array([rng.uniform(-0.6, 0.6) * z, 1.65, z])
            dims = np.array(_SIZES[cls]) * rng.uniform(0.8, 1.2, 3)
            d.append(obj(cls, loc, dims, rng.uniform(-np.pi, np.pi), score=rng.uniform(0, 0.7)))
        order = rng.permutation(len(d))
        gts.append(g)
        dets.append([d[i] for i in order])
    return gts, dets


def _time(fn, repeat: int) -> tuple[float, list[float], float, object]:
    """(median wall s, wall times, median CPU s of this process, last result)."""
    out = fn()  # warm-up
    times, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(times), times, statistics.median(cpu), out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=FRAMES)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)

    t = time.perf_counter()
    gts, dets = make_case(args.frames)
    n_gt = sum(len(g) for g in gts)
    n_det = sum(len(d) for d in dets)
    print(f"case: {args.frames} frames, {n_gt / args.frames:.1f} GT and {n_det / args.frames:.1f} "
          f"detections per frame (made in {time.perf_counter() - t:.1f} s)")
    with tempfile.TemporaryDirectory() as tmp:
        gt_dir, det_dir = Path(tmp) / "label_2", Path(tmp) / "results"
        for i, (g, d) in enumerate(zip(gts, dets)):
            write_label(gt_dir / f"{i:06d}.txt", g, precision=2)
            write_label(det_dir / f"{i:06d}.txt", d, precision=4)
        folders_s, folders_all, folders_cpu, result = _time(
            lambda: evaluate_folders(gt_dir, det_dir), args.repeat)
    memory_s, memory_all, memory_cpu, _ = _time(lambda: evaluate(gts, dets), args.repeat)
    print(format_table(result))
    print(f"evaluate_folders (read + metric): median {folders_s:.2f} s wall "
          f"({', '.join(f'{x:.2f}' for x in folders_all)}), {folders_cpu:.2f} s CPU")
    print(f"evaluate (in memory):            median {memory_s:.2f} s wall "
          f"({', '.join(f'{x:.2f}' for x in memory_all)}), {memory_cpu:.2f} s CPU")
    print("(wall times on a shared machine are noisy; CPU time counts every thread)")
    print(f"target < {TARGET_S:.0f} s: {'met' if folders_s < TARGET_S else 'NOT met'}")
    return {
        "frames": args.frames,
        "gt per frame": round(n_gt / args.frames, 2),
        "detections per frame": round(n_det / args.frames, 2),
        "evaluate_folders end to end (s)": round(folders_s, 3),
        "evaluate_folders CPU (s)": round(folders_cpu, 3),
        "evaluate in memory (s)": round(memory_s, 3),
        "evaluate in memory CPU (s)": round(memory_cpu, 3),
        "Car 3d R40 moderate": round(result["Car"]["AP_R40"]["3d"][1], 4),
    }


if __name__ == "__main__":
    main()
