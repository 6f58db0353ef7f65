"""Statistics of the simulated world, as plots and a table.

From N frames of ``parta2.data.synthetic.simulate_frame`` (seed S): points per labelled
object against its range, the intensity histogram (all points, car points, ground),
the heading histogram of the labelled cars (LiDAR frame, and relative to the road at
the car), and the l / w / h distributions of Car, Pedestrian and Cyclist labels next to
the published KITTI figures the world is built from (``objects.SIZE_STATS``: means and,
for Car, the spread of Wang et al., CVPR 2020; docs/synthetic-data.md). Writes
``world_points_vs_range.png``, ``world_intensity.png``, ``world_headings.png`` and
``world_sizes.png`` to ``--out`` (default ``docs/figures/``) and prints a table.

Shapes: M labelled objects over all frames; N points of one frame.

Usage: ``python benchmarks/world_stats.py [--frames 60] [--seed 0] [--out docs/figures]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from parta2.data.synthetic import simulate_frame
from parta2.data.synthetic.objects import SIZE_STATS

FRAMES = 60
OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"
CLASSES = ("Car", "Pedestrian", "Cyclist")
COLORS = {"Car": "#e41a1c", "Pedestrian": "#377eb8", "Cyclist": "#4daf4a"}
# KITTI Car label statistics, mean and std (m): Wang et al., "Train in Germany, Test in the
# USA", CVPR 2020 (objects.py docstring); Pedestrian / Cyclist: the KITTI anchor means only.
KITTI_SIZES = {"Car": ((3.88, 0.43), (1.63, 0.10), (1.52, 0.13)),
               "Pedestrian": ((0.8, None), (0.6, None), (1.73, None)),
               "Cyclist": ((1.76, None), (0.6, None), (1.73, None))}


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=np.float64)))


def collect(frames: int, seed: int) -> dict:
    """Per labelled object (M,): class, box (M,7) LiDAR, points, range, heading relative
    to the road; intensities of all / car / ground points (concatenated); seconds."""
    names, boxes, npts, rel = [], [], [], []
    inten_all, inten_car, inten_ground = [], [], []
    t0 = time.perf_counter()
    for i in range(frames):
        f = simulate_frame(seed, i)
        g = f.scene.ground
        names += [o.type for o in f.labelled]
        boxes.append(f.boxes)
        npts.append(f.num_points)
        u, _ = g.to_road(f.boxes[:, 0], f.boxes[:, 1])
        rel.append(_wrap(f.boxes[:, 6] - g.road_heading(u)))
        inten_all.append(f.points[:, 3])
        owner = f.point_owner
        cars = np.array([o.name == "Car" for o in f.scene.objects] + [False])
        inten_car.append(f.points[cars[np.where(owner >= 0, owner, -1)], 3])
        inten_ground.append(f.points[owner < 0, 3])
    seconds = time.perf_counter() - t0
    boxes = np.concatenate(boxes)
    return {"names": np.array(names), "boxes": boxes, "num_points": np.concatenate(npts),
            "range": np.hypot(boxes[:, 0], boxes[:, 1]), "heading_road": np.concatenate(rel),
            "intensity": {"all points": np.concatenate(inten_all),
                          "car points": np.concatenate(inten_car),
                          "ground points": np.concatenate(inten_ground)},
            "seconds": seconds, "frames": frames}


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def plot_points_vs_range(s: dict, out: Path) -> Path:
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for cls in CLASSES:
        m = (s["names"] == cls) & (s["num_points"] > 0)
        ax.scatter(s["range"][m], s["num_points"][m], s=4, alpha=0.5, color=COLORS[cls],
                   label=f"{cls} ({m.sum()})")
    ax.set_yscale("log")
    ax.set_xlabel("range in the ground plane (m)")
    ax.set_ylabel("LiDAR points on the object")
    ax.set_title(f"points per labelled object ({s['frames']} frames)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, out / "world_points_vs_range.png")


def plot_intensity(s: dict, out: Path) -> Path:
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    bins = np.linspace(0, 1, 51)
    for name, values in s["intensity"].items():
        ax.hist(values, bins=bins, histtype="step", density=True, label=f"{name} ({len(values)})")
    ax.set_yscale("log")
    ax.set_xlabel("intensity (KITTI scale 0-1)")
    ax.set_ylabel("density")
    ax.set_title("intensity histogram")
    ax.legend()
    return _save(fig, out / "world_intensity.png")


def plot_headings(s: dict, out: Path) -> Path:
    fig = Figure(figsize=(11, 4.5))
    car = s["names"] == "Car"
    bins = np.linspace(-np.pi, np.pi, 37)
    for k, (values, what) in enumerate(((_wrap(s["boxes"][car, 6]), "LiDAR frame (ego x = 0)"),
                                        (s["heading_road"][car], "relative to the road there"))):
        ax = fig.add_subplot(1, 2, k + 1)
        ax.hist(values, bins=bins, color=COLORS["Car"])
        ax.set_xlabel("Car heading (rad)")
        ax.set_ylabel("labels")
        ax.set_title(f"Car heading, {what}")
        ax.set_xticks(np.linspace(-np.pi, np.pi, 9))
        ax.set_xticklabels(["-pi", "", "-pi/2", "", "0", "", "pi/2", "", "pi"])
    return _save(fig, out / "world_headings.png")


def plot_sizes(s: dict, out: Path) -> Path:
    fig = Figure(figsize=(12, 9))
    for r, cls in enumerate(CLASSES):
        m = s["names"] == cls
        for c, dim in enumerate("lwh"):
            ax = fig.add_subplot(3, 3, 3 * r + c + 1)
            values = s["boxes"][m, 3 + c]
            ax.hist(values, bins=30, color=COLORS[cls], alpha=0.7,
                    label=f"labels: {values.mean():.2f} +- {values.std():.2f}" if m.any() else "")
            mean, std = KITTI_SIZES[cls][c]
            ax.axvline(mean, color="k", lw=1.5, label=f"KITTI mean {mean:.2f}")
            if std is not None:
                for x in (mean - std, mean + std):
                    ax.axvline(x, color="k", ls="--", lw=1)
                ax.lines[-1].set_label(f"KITTI +- std {std:.2f}")
            ax.set_title(f"{cls} {dim} (m)")
            ax.legend(fontsize=7)
    return _save(fig, out / "world_sizes.png")


def table(s: dict) -> dict:
    """The figures the plots show, as numbers."""
    out = {"frames": s["frames"], "frames/s (simulate_frame, wall)": round(
        s["frames"] / s["seconds"], 2)}
    car = s["names"] == "Car"
    h = np.abs(s["heading_road"][car])
    along = np.minimum(h, np.pi - h)
    ego = np.abs(_wrap(s["boxes"][car, 6]))
    ego_along = np.minimum(ego, np.pi - ego)
    out["Car labels"] = int(car.sum())
    out["Car share within 10 deg of the road axis"] = round(float((along < np.deg2rad(10)).mean()), 3)
    out["Car share > 20 deg off the road axis"] = round(float((along > np.deg2rad(20)).mean()), 3)
    out["Car share within 10 deg of the ego x axis (either way)"] = round(
        float((ego_along < np.deg2rad(10)).mean()), 3)
    hist, _ = np.histogram(_wrap(s["boxes"][car, 6]), bins=4, range=(-np.pi, np.pi))
    out["Car heading quadrants (-pi..pi)"] = hist.tolist()
    for cls in CLASSES:
        m = s["names"] == cls
        if m.any():
            sz = s["boxes"][m, 3:6]
            out[f"{cls} l/w/h mean"] = np.round(sz.mean(0), 2).tolist()
            out[f"{cls} l/w/h std"] = np.round(sz.std(0), 3).tolist()
            out[f"{cls} configured mean/std"] = [(m_, s_) for m_, s_, *_ in SIZE_STATS[cls]]
    for lo, hi in ((0, 10), (10, 20), (20, 30), (30, 40), (40, 60), (60, 80)):
        m = car & (s["range"] >= lo) & (s["range"] < hi)
        if m.any():
            out[f"Car points, median, {lo}-{hi} m"] = int(np.median(s["num_points"][m]))
    for name, v in s["intensity"].items():
        out[f"intensity {name} mean / median"] = [round(float(v.mean()), 3),
                                                  round(float(np.median(v)), 3)]
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=FRAMES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    simulate_frame(args.seed, 10_000)  # warm-up (imports, ray tables)
    s = collect(args.frames, args.seed)
    paths = [plot_points_vs_range(s, args.out), plot_intensity(s, args.out),
             plot_headings(s, args.out), plot_sizes(s, args.out)]
    result = table(s)
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:<{width}}  {v}")
    for path in paths:
        print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
