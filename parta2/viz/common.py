"""Colours and input checks shared by the BEV pictures and the HTML viewer.

The paper's signature picture (Fig. 1 / Fig. 4) colours each foreground point
by its intra-object part location (DESIGN.md §2): RGB = (x, y, z) part
location in [0, 1]^3, so the front of an object is red-ish, its left side
green-ish and its top blue-ish; the box centre is mid grey (0.5, 0.5, 0.5).
Background points are drawn grey, lighter with height.

Shape shorthand: N points, K boxes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "GT_COLOR",
    "PROPOSAL_COLOR",
    "CLASS_COLORS",
    "FG_THRESHOLD",
    "to_numpy",
    "height_grey",
    "point_colors",
    "foreground_mask",
    "class_color",
    "as_boxes",
    "per_item",
    "box_names",
]

GT_COLOR = "#00c000"  # ground truth: green
PROPOSAL_COLOR = "#3a7bd5"  # stage-I proposals: blue, drawn thin and dashed
# Predicted boxes per class; the first entries match the default classes
# (Car, Pedestrian, Cyclist). Unknown names cycle through the rest. No green
# (reserved for GT).
CLASS_COLORS = {"Car": "#e41a1c", "Pedestrian": "#ff7f00", "Cyclist": "#d01cd0"}
_EXTRA_COLORS = ("#a65628", "#f781bf", "#984ea3", "#999900", "#e7298a")
PRED_COLOR = "#e41a1c"  # predictions without a class name: red

# A point is foreground (coloured by its part location) when its predicted
# foreground probability is at least this (the paper's segmentation threshold).
FG_THRESHOLD = 0.5

# Grey levels of background points, at the bottom / top of the height range.
_GREY_LOW, _GREY_HIGH = 0.45, 0.85
# Height range (metres, LiDAR frame) mapped onto those grey levels.
_Z_LOW, _Z_HIGH = -2.5, 1.0


def to_numpy(x, name: str = "array", dtype=np.float64) -> np.ndarray | None:
    """``x`` (numpy, torch or a sequence) as a numpy array of ``dtype``; None stays None."""
    if x is None:
        return None
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert {type(x).__name__} to a {dtype} array") from exc


def height_grey(z: np.ndarray) -> np.ndarray:
    """(N,) heights -> (N, 3) RGB greys in [0, 1], lighter with height."""
    t = np.clip((np.asarray(z, np.float64) - _Z_LOW) / (_Z_HIGH - _Z_LOW), 0.0, 1.0)
    g = _GREY_LOW + (_GREY_HIGH - _GREY_LOW) * t
    return np.repeat(g[:, None], 3, axis=1)


def foreground_mask(n: int, part_locs: np.ndarray | None, fg_scores: np.ndarray | None,
                    threshold: float = FG_THRESHOLD) -> np.ndarray:
    """(N,) bool: the points drawn in part colours.

    No ``part_locs`` -> none; ``part_locs`` without ``fg_scores`` -> every point
    with finite part locations; with ``fg_scores`` -> ``fg_scores >= threshold``.
    """
    if part_locs is None:
        return np.zeros(n, dtype=bool)
    mask = np.isfinite(part_locs).all(axis=1)
    if fg_scores is not None:
        mask &= fg_scores >= threshold
    return mask


def point_colors(points: np.ndarray, part_locs: np.ndarray | None = None,
                 fg_scores: np.ndarray | None = None,
                 threshold: float = FG_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """Per-point colours.

    Args:
        points: (N, 3+C) LiDAR points.
        part_locs: optional (N, 3) part locations in [0, 1]^3 (values outside
            are clipped; NaN rows count as background).
        fg_scores: optional (N,) foreground probabilities.
    Returns:
        ``(rgb (N, 3) float in [0, 1], fg (N,) bool)``: part colour for
        foreground points, height grey for the others.
    """
    rgb = height_grey(points[:, 2])
    fg = foreground_mask(len(points), part_locs, fg_scores, threshold)
    if fg.any():
        rgb[fg] = np.clip(part_locs[fg], 0.0, 1.0)
    return rgb, fg


def class_color(name: str | None, class_names: Sequence[str] = ()) -> str:
    """The colour of a predicted box of class ``name`` (red when unnamed)."""
    if not name:
        return PRED_COLOR
    if name in CLASS_COLORS:
        return CLASS_COLORS[name]
    names = [n for n in class_names if n not in CLASS_COLORS]
    idx = names.index(name) if name in names else sum(map(ord, name))
    return _EXTRA_COLORS[idx % len(_EXTRA_COLORS)]


# --------------------------------------------------------------------------- input checks


def as_boxes(x, name: str, fn: str = "draw_bev") -> np.ndarray:
    """``x`` as (K, 7) float64 LiDAR boxes (None or empty -> (0, 7)); ValueError otherwise."""
    a = to_numpy(x, name)
    if a is None or a.size == 0:
        return np.zeros((0, 7))
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"{fn}: '{name}' must be (K, 7) LiDAR boxes, got {a.shape}")
    return a


def per_item(x, n: int, name: str, what: str, fn: str = "draw_bev",
             dtype=np.float64) -> np.ndarray | None:
    """``x`` as a numpy array of ``n`` rows (None stays None); ValueError naming ``name``."""
    a = to_numpy(x, name, dtype)
    if a is not None and len(a) != n:
        raise ValueError(f"{fn}: '{name}' has {len(a)} entries for {n} {what}")
    return a


def box_names(labels, names: Sequence[str] | None, k: int, fn: str = "draw_bev") -> list[str]:
    """Per-box class names from labels 1..C + class names, or per-box strings."""
    if labels is None:
        return [""] * k
    if hasattr(labels, "detach"):
        labels = labels.detach().cpu().numpy()
    labels = list(labels)
    if len(labels) != k:
        raise ValueError(f"{fn}: 'labels' has {len(labels)} entries for {k} predicted boxes")
    if all(isinstance(v, str) for v in labels):
        return [str(v) for v in labels]
    if names is None:
        return [f"class {int(v)}" for v in labels]
    out = []
    for v in labels:
        i = int(v) - 1
        out.append(names[i] if 0 <= i < len(names) else f"class {int(v)}")
    return out
