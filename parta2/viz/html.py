"""A self-contained interactive 3D page of one frame: points, GT and predicted boxes.

The page works offline: its script and stylesheet are inline
(``parta2.viz.viewer_js``), nothing is fetched when it is viewed (no CDN, no
fonts, no images), and the frame is embedded as JSON in
``<script type="application/json" id="parta2-data">``::

    {"title": str, "n": N,
     "xyz": [3N ints]            LiDAR x, y, z in centimetres (rounded),
     "part": [3N ints] | null    0..255 RGB: part location of foreground points
                                 (as the BEV pictures), height grey elsewhere,
     "z_range": [lo, hi]         heights of the height colour map (metres),
     "target": [x, y, z], "dist": d     the initial orbit centre and distance,
     "gt" / "pred" / "proposals": {"corners": [K][8][3] metres (cm-rounded,
         ``parta2.geometry.boxes_to_corners`` order), "labels": [K] | null,
         "scores": [K] | null, "colors": [K] "#rrggbb" | null},
     "gt_color", "proposal_color": "#rrggbb"}

At most ``max_points`` (default 60 000) points are embedded: every
foreground (part-coloured) point first, then a random subset (seed 0) of the
others, so that a frame stays around 1-2 MB. Controls are described in
``parta2.viz.viewer_js``.

Shape shorthand: N points, K boxes.
"""

from __future__ import annotations

import html as html_lib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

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
from parta2.viz.viewer_js import CSS, JS

__all__ = ["write_html", "html_page", "page_data", "MAX_POINTS"]

MAX_POINTS = 60_000


def _subsample(n: int, fg: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` points: foreground first, then random others."""
    if n <= max_points:
        return np.arange(n)
    rng = np.random.default_rng(0)
    fg_idx, bg_idx = np.flatnonzero(fg), np.flatnonzero(~fg)
    if len(fg_idx) >= max_points:
        return np.sort(rng.choice(fg_idx, max_points, replace=False))
    rest = rng.choice(bg_idx, max_points - len(fg_idx), replace=False)
    return np.sort(np.concatenate([fg_idx, rest]))


def _box_set(boxes: np.ndarray, labels=None, scores=None, colors=None) -> dict:
    import torch

    from parta2.geometry import boxes_to_corners

    corners = (boxes_to_corners(torch.as_tensor(boxes, dtype=torch.float64)).numpy()
               if len(boxes) else np.zeros((0, 8, 3)))
    return {
        "corners": np.round(corners, 2).tolist(),
        "labels": None if labels is None else [str(v) for v in labels],
        "scores": None if scores is None else [round(float(s), 3) for s in scores],
        "colors": colors,
    }


def page_data(points, gt_boxes=None, pred_boxes=None, scores=None, labels=None,
              names: Sequence[str] | None = None, part_locs=None, fg_scores=None,
              proposals=None, title: str = "parta2", max_points: int = MAX_POINTS,
              fg_threshold: float = FG_THRESHOLD) -> dict:
    """The JSON-ready dict a page embeds (fields: see the module doc; arguments: ``write_html``)."""
    pts = to_numpy(points, "points")
    if pts is None or pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"write_html: 'points' must be (N, 3+C), got "
                         f"{None if pts is None else pts.shape}")
    pts = pts[:, :3]
    part = per_item(part_locs, len(pts), "part_locs", "points", "write_html")
    if part is not None and (part.ndim != 2 or part.shape[1] != 3):
        raise ValueError(f"write_html: 'part_locs' must be (N, 3), got {part.shape}")
    fg_scores = per_item(fg_scores, len(pts), "fg_scores", "points", "write_html")
    finite = np.isfinite(pts).all(axis=1)
    rgb, fg = point_colors(pts, part, fg_scores, fg_threshold)
    pts, rgb, fg = pts[finite], rgb[finite], fg[finite]
    keep = _subsample(len(pts), fg, max_points)
    pts, rgb = pts[keep], rgb[keep]

    gt = as_boxes(gt_boxes, "gt_boxes", "write_html")
    pred = as_boxes(pred_boxes, "pred_boxes", "write_html")
    props = as_boxes(proposals, "proposals", "write_html")
    pred_scores = per_item(scores, len(pred), "scores", "predicted boxes", "write_html")
    pred_names = box_names(labels, names, len(pred), "write_html")
    if len(pts):
        lo, hi = np.percentile(pts[:, 2], [2, 98])
        target = np.median(pts, axis=0)
        extent = float(np.percentile(np.linalg.norm(pts[:, :2] - target[:2], axis=1), 90))
    else:
        lo, hi, target, extent = -2.0, 1.0, np.zeros(3), 20.0
    return {
        "title": str(title),
        "n": len(pts),
        "xyz": np.round(pts * 100).astype(np.int64).reshape(-1).tolist(),
        "part": None if part is None else np.round(rgb * 255).astype(np.int64).reshape(-1).tolist(),
        "z_range": [round(float(lo), 2), round(float(max(hi, lo + 0.5)), 2)],
        "target": np.round(target, 2).tolist(),
        "dist": round(max(5.0, 1.2 * extent), 2),
        "gt": _box_set(gt),
        "pred": _box_set(pred, pred_names, pred_scores,
                         [class_color(nm, names or ()) for nm in pred_names]),
        "proposals": _box_set(props),
        "gt_color": GT_COLOR,
        "proposal_color": PROPOSAL_COLOR,
    }


def _json_for_script(data: dict) -> str:
    """JSON safe inside ``<script>``: ``<``, ``>`` and ``&`` escaped (no ``</script>``)."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def html_page(data: dict) -> str:
    """The complete page (a str) around ``page_data(...)``."""
    title = html_lib.escape(data["title"])
    swatches = "".join(
        f'<span class="sw" style="background:{c}"></span>{html_lib.escape(t)} '
        for c, t in ((GT_COLOR, "GT"), (class_color("Car"), "Car"),
                     (class_color("Pedestrian"), "Pedestrian"), (class_color("Cyclist"), "Cyclist"),
                     (PROPOSAL_COLOR, "proposals"))
    )
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>{CSS}</style>
</head>
<body>
<canvas id="view"></canvas>
<canvas id="labels"></canvas>
<div id="panel">
<h1 id="title">{title}</h1>
<label><input type="checkbox" id="part"> part colours (RGB = part location x, y, z)</label>
<label><input type="checkbox" id="gt"> ground-truth boxes</label>
<label><input type="checkbox" id="pred"> predicted boxes</label>
<label><input type="checkbox" id="prop"> proposals</label>
<label>min score <input type="range" id="score" min="0" max="1" step="0.05" value="0">
<span id="scoreval">0.00</span></label>
<div class="info">{swatches}</div>
<div class="info" id="info"></div>
<div class="info" id="renderer"></div>
<div class="help">drag: orbit &middot; right/shift-drag: pan &middot; wheel: zoom &middot;
r: reset &middot; t: top view &middot; p: part colours &middot; +/-: point size &middot; h: hide this panel</div>
</div>
<script type="application/json" id="parta2-data">{_json_for_script(data)}</script>
<script>{JS}</script>
</body>
</html>
"""


def write_html(path: str | Path, points, gt_boxes=None, pred_boxes=None, scores=None,
               labels=None, names: Sequence[str] | None = None, part_locs=None,
               fg_scores=None, proposals=None, title: str = "parta2",
               max_points: int = MAX_POINTS) -> Path:
    """Write the interactive page of one frame; returns ``path``.

    Arrays may be numpy or torch (any device); the arguments mean what they
    mean for :func:`parta2.viz.bev.draw_bev`.

    Args:
        path: the ``.html`` file to write (folders are created).
        points: (N, 3+C) LiDAR points.
        gt_boxes / pred_boxes / proposals: (M, 7) / (K, 7) / (R, 7) LiDAR boxes.
        scores: (K,) scores; labels: (K,) labels 1..C (with ``names``) or names.
        part_locs: (N, 3) part locations in [0, 1]^3; fg_scores: (N,).
        title: page title.
        max_points: points embedded at most (foreground first).
    """
    data = page_data(points, gt_boxes, pred_boxes, scores, labels, names, part_locs, fg_scores,
                     proposals, title, max_points)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(html_page(data), encoding="utf-8")
    return path
