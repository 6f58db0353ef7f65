"""Bird's-eye-view PNGs of a LiDAR frame: points, part colours, GT and predicted boxes.

``draw_bev`` is headless by construction: it builds a bare matplotlib
``Figure`` on the Agg canvas (no ``pyplot``, no display, no global state), so
it runs on servers and in tests. The view is the LiDAR frame seen from above
with x (forward) pointing up and y (left) pointing left; axes are in metres.

- points: foreground points (``fg_scores >= 0.5``, or every point with part
  locations when no scores are given) coloured by their part location,
  RGB = (x, y, z) in [0, 1]^3 as in the paper's Fig. 1 / 4; the others grey,
  lighter with height (``parta2.viz.common``);
- GT boxes green; predicted boxes in their class colour (red for Car) with
  ``name score`` beside them; proposals thin, dashed, blue; every box has a
  heading mark, a line from its centre to the middle of its front face.

:mod:`parta2.viz.sources` says where the frames and detections come from,
:mod:`parta2.viz.pictures` writes a folder of them (``parta2 viz``).

Shape shorthand: N points, K boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from parta2.viz.common import (
    FG_THRESHOLD,
    GT_COLOR,
    PROPOSAL_COLOR,
    as_boxes,
    box_names,
    class_color,
    per_item,
    point_colors,
    to_numpy,
)

__all__ = ["draw_bev", "bev_corners", "DEFAULT_SIZE", "DEFAULT_RANGE"]

DEFAULT_SIZE = (1000, 900)  # (width, height) pixels of a picture
DEFAULT_RANGE = (0.0, -40.0, 70.4, 40.0)  # (x0, y0, x1, y1) metres: DESIGN.md §4 input range
_DPI = 100
_MAX_POINTS = 200_000  # points drawn at most (a random subset beyond that; seed 0)
_MARGIN = 2.0  # metres around the points/boxes when no range is given
_AXES_BG = "#101010"
_BG_POINT_SIZE, _FG_POINT_SIZE = 1.0, 3.0  # scatter sizes, points^2


# --------------------------------------------------------------------------- geometry


def bev_corners(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BEV outline and heading mark of LiDAR boxes.

    Args:
        boxes: (K, 7) LiDAR boxes (numpy or torch).
    Returns:
        ``(outline (K, 4, 2), front (K, 2))``: the bottom-face corners in
        ``parta2.geometry.boxes_to_corners`` order (front-left, front-right,
        rear-right, rear-left) as LiDAR ``(x, y)``, and the middle of the front
        face (the end of the heading mark).
    """
    import torch

    from parta2.geometry import boxes_to_corners

    b = torch.as_tensor(as_boxes(boxes, "boxes"), dtype=torch.float64)
    if len(b) == 0:
        return np.zeros((0, 4, 2)), np.zeros((0, 2))
    corners = boxes_to_corners(b).numpy()[:, :4, :2]  # (K, 4, 2) bottom face
    return corners, 0.5 * (corners[:, 0] + corners[:, 1])


def _segments(boxes: np.ndarray) -> np.ndarray:
    """(K*5, 2, 2) line segments in plot coordinates (y, x): 4 edges + heading mark."""
    outline, front = bev_corners(boxes)
    if len(outline) == 0:
        return np.zeros((0, 2, 2))
    start = outline  # (K, 4, 2)
    end = np.roll(outline, -1, axis=1)  # (K, 4, 2) next corner
    edges = np.stack([start, end], axis=2)  # (K, 4, 2 ends, 2 xy)
    mark = np.stack([boxes[:, None, 0:2], front[:, None]], axis=2)  # (K, 1, 2, 2)
    segs = np.concatenate([edges, mark], axis=1).reshape(-1, 2, 2)  # (K*5, 2, 2)
    return segs[..., ::-1]  # plot coordinates: horizontal = y, vertical = x


def _view_range(point_cloud_range, points: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray:
    """(x0, y0, x1, y1) metres of the view."""
    if point_cloud_range is not None:
        r = np.asarray(point_cloud_range, np.float64).reshape(-1)
        if r.size == 6:
            return r[[0, 1, 3, 4]]
        if r.size == 4:
            return r
        raise ValueError(f"draw_bev: point_cloud_range must have 6 (or 4) values, got {r.size}")
    xy = [points[:, :2]] + [b[:, :2] for b in boxes if len(b)]
    xy = np.concatenate(xy) if sum(len(a) for a in xy) else np.zeros((0, 2))
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) == 0:
        return np.asarray(DEFAULT_RANGE)
    lo, hi = xy.min(axis=0) - _MARGIN, xy.max(axis=0) + _MARGIN
    return np.array([lo[0], lo[1], hi[0], hi[1]])


# --------------------------------------------------------------------------- drawing


def draw_bev(
    points,
    gt_boxes=None,
    pred_boxes=None,
    scores=None,
    labels=None,
    names: Sequence[str] | None = None,
    part_locs=None,
    fg_scores=None,
    proposals=None,
    point_cloud_range=None,
    out_path: str | Path | None = None,
    title: str | None = None,
    size: tuple[int, int] = DEFAULT_SIZE,
    min_score: float = 0.0,
    fg_threshold: float = FG_THRESHOLD,
) -> Figure | Path:
    """A bird's-eye-view picture of one frame (see the module doc for the colours).

    Every array may be numpy or torch (any device).

    Args:
        points: (N, 3+C) LiDAR points ``x, y, z, ...``.
        gt_boxes: (M, 7) LiDAR ground-truth boxes, drawn green.
        pred_boxes: (K, 7) LiDAR predicted boxes, drawn in class colours.
        scores: (K,) scores of ``pred_boxes``, written beside them.
        labels: (K,) int labels 1..C (class ``names[label - 1]``) or (K,)
            class-name strings of ``pred_boxes``.
        names: class names indexed by ``label - 1`` (``Detections.names``).
        part_locs: (N, 3) predicted part locations in [0, 1]^3 of ``points``.
        fg_scores: (N,) foreground probabilities of ``points``; points below
            ``fg_threshold`` are background (grey).
        proposals: (R, 7) LiDAR stage-I proposals, thin dashed blue.
        point_cloud_range: the view ``(x0, y0, z0, x1, y1, z1)`` (or
            ``(x0, y0, x1, y1)``); default: the points and boxes plus 2 m.
        out_path: write a PNG there and return its Path; None: return the Figure.
        title: text above the picture.
        size: ``(width, height)`` pixels of the PNG.
        min_score: predicted boxes scoring below are not drawn.
    Returns:
        The ``Path`` written, or the matplotlib ``Figure`` (Agg canvas) if no
        ``out_path``.
    Raises:
        ValueError: arrays of the wrong shape or length.
    """
    pts = to_numpy(points, "points")
    if pts is None or pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"draw_bev: 'points' must be (N, 3+C), got "
                         f"{None if pts is None else pts.shape}")
    n = len(pts)
    part = per_item(part_locs, n, "part_locs", "points")
    if part is not None and (part.ndim != 2 or part.shape[1] != 3):
        raise ValueError(f"draw_bev: 'part_locs' must be (N, 3), got {part.shape}")
    fg_scores = per_item(fg_scores, n, "fg_scores", "points")
    gt = as_boxes(gt_boxes, "gt_boxes")
    pred = as_boxes(pred_boxes, "pred_boxes")
    props = as_boxes(proposals, "proposals")
    k = len(pred)
    pred_scores = per_item(scores, k, "scores", "predicted boxes")
    pred_names = box_names(labels, names, k)
    if pred_scores is not None and min_score > 0:
        keep = pred_scores >= min_score
        pred, pred_scores = pred[keep], pred_scores[keep]
        pred_names = [nm for nm, ok in zip(pred_names, keep) if ok]

    x0, y0, x1, y1 = _view_range(point_cloud_range, pts, [gt, pred, props])
    fig = Figure(figsize=(size[0] / _DPI, size[1] / _DPI), dpi=_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.07, 0.06, 0.9, 0.88))
    ax.set_facecolor(_AXES_BG)
    ax.set_xlim(y1, y0)  # +y (left) to the left
    ax.set_ylim(x0, x1)  # +x (forward) up
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title, fontsize=10)

    rgb, fg = point_colors(pts, part, fg_scores, fg_threshold)
    inside = ((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
              & np.isfinite(pts[:, :3]).all(axis=1))
    idx = np.flatnonzero(inside)
    if len(idx) > _MAX_POINTS:
        idx = np.sort(np.random.default_rng(0).choice(idx, _MAX_POINTS, replace=False))
    for sel, s in ((idx[~fg[idx]], _BG_POINT_SIZE), (idx[fg[idx]], _FG_POINT_SIZE)):
        if len(sel):
            ax.scatter(pts[sel, 1], pts[sel, 0], c=rgb[sel], s=s, marker="s", linewidths=0,
                       rasterized=True)

    handles = []
    if len(props):
        ax.add_collection(LineCollection(_segments(props), colors=PROPOSAL_COLOR, linewidths=0.6,
                                         linestyles="dashed", alpha=0.8))
        handles.append(Line2D([], [], color=PROPOSAL_COLOR, lw=0.8, ls="--",
                              label=f"proposals ({len(props)})"))
    if len(gt):
        ax.add_collection(LineCollection(_segments(gt), colors=GT_COLOR, linewidths=1.4))
        handles.append(Line2D([], [], color=GT_COLOR, lw=1.4, label=f"ground truth ({len(gt)})"))
    if len(pred):
        colors = [class_color(nm, names or ()) for nm in pred_names]
        seg_colors = [c for c in colors for _ in range(5)]  # 5 segments per box
        ax.add_collection(LineCollection(_segments(pred), colors=seg_colors, linewidths=1.2))
        for nm in dict.fromkeys(pred_names):
            count = pred_names.count(nm)
            handles.append(Line2D([], [], color=class_color(nm, names or ()), lw=1.2,
                                  label=f"{nm or 'predicted'} ({count})"))
        _label_boxes(ax, pred, pred_scores, pred_names, colors, (x0, y0, x1, y1))
    if fg.any():
        handles.append(Line2D([], [], ls="", marker="s", color="#ff8040", markersize=4,
                              label="RGB = part location (x, y, z)"))
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.7)

    if out_path is None:
        return fig
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=_DPI, format="png")
    return out_path


def _label_boxes(ax, boxes: np.ndarray, scores: np.ndarray | None, names: list[str],
                 colors: list[str], view: tuple[float, float, float, float]) -> None:
    """``name score`` beside each predicted box (at its front-left corner)."""
    outline, _ = bev_corners(boxes)
    x0, y0, x1, y1 = view
    for i in range(len(boxes)):  # one text per box: K <= a few hundred
        text = " ".join(t for t in (names[i], None if scores is None else f"{scores[i]:.2f}") if t)
        cx, cy = outline[i, :, 0].max(), outline[i, :, 1].max()  # front/left extremes
        if not text or not (x0 <= cx <= x1 and y0 <= cy <= y1):
            continue
        ax.text(cy, cx, text, color=colors[i], fontsize=6, ha="right", va="bottom", clip_on=True)

