"""Draw ``docs/images/synthetic_frame.png``: one simulated frame and its KITTI labels.

Top: bird's-eye view of the full 360 degree sweep (x forward to the right, y left up),
points coloured by height, label boxes in their class colour with a heading mark
(solid: occlusion 0, dashed: 1, dotted: 2), the camera's field of view. Bottom: the
``image_2`` rendering (the sweep projected into camera 2, colour = depth) with the
labels' 2D boxes (DontCare grey).

Usage: ``python docs/figures/synthetic_frame.py [--seed 0] [--index 15] [--out PATH]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from parta2.data.synthetic import difficulty, render_image, simulate_frame

COLORS = {"Car": "#e41a1c", "Van": "#ff7f00", "Truck": "#a65628", "Pedestrian": "#377eb8",
          "Cyclist": "#4daf4a", "DontCare": "#bbbbbb"}
STYLES = {0: "-", 1: "--", 2: ":"}
OUT = Path(__file__).resolve().parents[1] / "images" / "synthetic_frame.png"


def draw(seed: int, index: int, out: Path) -> Path:
    frame = simulate_frame(seed, index)
    fig = Figure(figsize=(14, 10.5), dpi=90)
    FigureCanvasAgg(fig)
    ax, ax_img = fig.add_axes([0.07, 0.40, 0.91, 0.56]), fig.add_axes([0.07, 0.01, 0.91, 0.31])
    p = frame.points
    keep = (p[:, 0] > -35) & (p[:, 0] < 75) & (np.abs(p[:, 1]) < 25)
    ax.scatter(p[keep, 0], p[keep, 1], s=0.15, c=p[keep, 2], cmap="viridis", vmin=-2.0,
               vmax=2.5, linewidths=0, rasterized=True)
    for (x, y, _, l, w, _, yaw), obj in zip(frame.boxes, frame.labelled):
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[l, w], [l, -w], [-l, -w], [-l, w], [l, w]]) / 2
        xy = local @ np.array([[c, s], [-s, c]]) + [x, y]
        color = COLORS.get(obj.type, "k")
        ax.plot(xy[:, 0], xy[:, 1], STYLES[obj.occluded], color=color, lw=1.4)
        ax.plot([x, x + c * l / 2], [y, y + s * l / 2], "-", color=color, lw=1.0)
    for sgn in (1, -1):  # camera field of view (+-40.7 deg)
        ax.plot([0, 75], [0, sgn * 75 * np.tan(np.deg2rad(40.7))], color="0.6", lw=0.8, ls="--")
    ax.set_xlim(-35, 75)
    ax.set_ylim(-25, 25)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    levels = [difficulty(o) for o in frame.labelled]
    ax.set_title(f"simulate_frame(seed={seed}, index={index}): {len(p)} points, "
                 f"{len(frame.labelled)} labels ({levels.count(0)} easy, {levels.count(1)} "
                 f"moderate, {levels.count(2)} hard), "
                 f"{len(frame.objects) - len(frame.labelled)} DontCare")
    for name in ("Car", "Van", "Truck", "Pedestrian", "Cyclist"):
        ax.plot([], [], color=COLORS[name], label=name)
    for occ, style in STYLES.items():
        ax.plot([], [], style, color="k", label=f"occluded {occ}")
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    ax_img.imshow(render_image(frame), interpolation="nearest")
    for obj in frame.objects:
        x1, y1, x2, y2 = obj.bbox
        ax_img.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.0,
                                   edgecolor=COLORS.get(obj.type, "w")))
    ax_img.set_axis_off()
    ax_img.set_title("image_2 rendering (colour = depth) with the labels' 2D boxes", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--index", type=int, default=15)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    print(draw(args.seed, args.index, args.out))


if __name__ == "__main__":
    main()
