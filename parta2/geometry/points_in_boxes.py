"""Which LiDAR points lie inside which boxes (DESIGN.md §2 box convention).

Shape shorthand: N points, M boxes, P candidate (point, box) pairs, Q (box, BEV row) runs.

A point p is inside box b when, in b's frame ``q = R(-heading) (p - centre)``
(:func:`~parta2.geometry.boxes.points_to_box_frame`), ``|q_x| <= dx/2 + eps``,
``|q_y| <= dy/2 + eps`` and ``|q_z| <= dz/2 + eps`` with ``eps = POINT_IN_BOX_EPS``
(1e-5 m): points exactly on a face (and within 10 micrometres of it, which absorbs
float32 rounding of coordinates up to ~100 m) count as inside. The test runs in float64.

Speed: the exact test only sees the candidates of :func:`box_candidates`, the one
candidate search of the package (also behind ``parta2.ops.roiaware_pool3d``): the
points inside the union of the boxes' bounding boxes are sorted into fine BEV rows
once, and each box looks up the points of its bounding rectangle row by row
(``searchsorted``). Work is proportional to the points near boxes, not N x M; no
Python loop over points or boxes. Not differentiable (inputs are detached).
"""

from __future__ import annotations

import torch
from torch import Tensor

from parta2.capture import capturing
from parta2.geometry.boxes import check_boxes, check_points, points_to_box_frame

__all__ = [
    "points_in_boxes",
    "points_in_boxes_mask",
    "points_in_boxes_pairs",
    "box_candidates",
    "POINT_IN_BOX_EPS",
]

# Face tolerance in metres (see module docstring).
POINT_IN_BOX_EPS = 1e-5
# Extra slack (metres) of the candidate rectangles, so that rounding in the rectangle (in
# the inputs' dtype) never drops a point the exact test would keep.
_PREFILTER_SLACK = 1e-3
# The BEV row height is the median box rectangle height / _ROWS_PER_BOX; columns are
# _COLS_PER_ROW times finer. Both are only a speed trade-off (fewer rows: more candidates;
# more: more lookups).
_ROWS_PER_BOX = 8
_COLS_PER_ROW = 8
# Upper bound on rows / columns of the BEV lookup grid (keeps int64 keys far from overflow).
_MAX_GRID_BINS = 2**20


def _check(points: Tensor, boxes: Tensor, fn: str) -> tuple[Tensor, Tensor]:
    """Validate; return detached working copies (half precision upcast to float32)."""
    check_points(points, fn, "points")
    check_boxes(boxes, fn, "boxes")
    if points.device != boxes.device:
        raise ValueError(
            f"{fn}: arguments 'points' and 'boxes' must be on one device, got {points.device} and {boxes.device}"
        )
    points, boxes = points[:, :3].detach(), boxes.detach()
    if points.dtype not in (torch.float32, torch.float64):
        points = points.float()
    return points, boxes


def points_in_boxes_pairs(points: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor]:
    """All (point, box) pairs with the point inside the box.

    Args:
        points: (N, 3+C) LiDAR points (only x, y, z used).
        boxes: (M, 7) LiDAR boxes.

    Returns:
        ``(point_idx, box_idx)``: (P,) int64 each, grouped by box (ascending); the order of
        the points within a box is unspecified.
    """
    points, boxes = _check(points, boxes, "points_in_boxes_pairs")
    return _pairs(points, boxes)


def _pairs(points: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor]:
    pt_idx, box_idx = box_candidates(points, boxes, POINT_IN_BOX_EPS)
    if not capturing() and pt_idx.numel() == 0:
        return pt_idx, box_idx
    bxs = boxes.double()
    q = points_to_box_frame(points.index_select(0, pt_idx).double(), bxs, box_idx)  # (P, 3) float64
    half = (bxs[:, 3:6] * 0.5).index_select(0, box_idx)  # (P, 3)
    inside = (q.abs() <= half + POINT_IN_BOX_EPS).all(dim=1)
    return pt_idx[inside], box_idx[inside]


def box_candidates(points: Tensor, boxes: Tensor, margin: float = POINT_IN_BOX_EPS) -> tuple[Tensor, Tensor]:
    """A superset of the (point, box) pairs with the point within ``margin`` of the box.

    The candidate search behind :func:`points_in_boxes_pairs` and RoI-aware pooling.
    Each box's BEV bounding rectangle (of the box grown by ``margin`` per side, plus a
    rounding slack) and z range are looked up on a fine BEV grid: the points inside the
    union of all the rectangles and z ranges are sorted by the key ``row * ncols + col``,
    and each rectangle covers, per row, one contiguous run of that order, found by
    ``searchsorted``. Rows and columns are monotone floor maps, so the lookup never misses
    a point of a rectangle. Arithmetic in the promoted dtype of the inputs (at least float32).

    Args:
        points: (N, 3+C) points (x, y, z used); non-finite points are never candidates.
        boxes: (M, 7) finite LiDAR boxes, same device.
        margin: the exact test's face tolerance (metres) the candidates must cover.

    Returns:
        ``(point_idx, box_idx)``: (P,) int64 each, grouped by box (ascending), within a box
        by BEV row then column. Unvalidated; not differentiable.
    """
    if capturing():
        return _dense_candidates(points, boxes, margin)
    device = points.device
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if boxes.shape[0] == 0 or points.shape[0] == 0:
        return empty, empty
    boxes, xyz, ex, ey, ez = _bev_extents(points, boxes, margin)
    x0, x1 = boxes[:, 0] - ex, boxes[:, 0] + ex
    y0, y1 = boxes[:, 1] - ey, boxes[:, 1] + ey
    z0, z1 = boxes[:, 2] - ez, boxes[:, 2] + ez
    ux0, ux1, uy0, uy1 = x0.min(), x1.max(), y0.min(), y1.max()
    near = (
        (xyz[:, 0] >= ux0) & (xyz[:, 0] <= ux1) & (xyz[:, 1] >= uy0) & (xyz[:, 1] <= uy1)
        & (xyz[:, 2] >= z0.min()) & (xyz[:, 2] <= z1.max())
    )  # (N,) also False for non-finite points
    near_idx = near.nonzero().squeeze(1)  # (N',)
    if near_idx.numel() == 0:
        return empty, empty
    row_h = torch.maximum(torch.median(2.0 * ey) / _ROWS_PER_BOX, (uy1 - uy0) / _MAX_GRID_BINS)
    col_w = torch.maximum(row_h / _COLS_PER_ROW, (ux1 - ux0) / _MAX_GRID_BINS)
    ncols = torch.floor((ux1 - ux0) / col_w).long() + 2

    def row_of(y):
        return torch.floor((y - uy0) / row_h).long()

    def col_of(x):
        return torch.floor((x - ux0) / col_w).long()

    p = xyz.index_select(0, near_idx)
    key = row_of(p[:, 1]) * ncols + col_of(p[:, 0])  # (N',)
    key, order = torch.sort(key)

    r0, r1 = row_of(y0), row_of(y1)  # (M,) first and last row of each rectangle
    c0, c1 = col_of(x0), col_of(x1)
    nrows = r1 - r0 + 1
    run_box = torch.repeat_interleave(torch.arange(boxes.shape[0], device=device), nrows)  # (Q,)
    run_row = r0.index_select(0, run_box) + _ragged_arange(nrows)  # (Q,)
    lo = torch.searchsorted(key, run_row * ncols + c0.index_select(0, run_box))
    hi = torch.searchsorted(key, run_row * ncols + c1.index_select(0, run_box), right=True)
    count = hi - lo  # (Q,) candidates per (box, row) run
    box_idx = torch.repeat_interleave(run_box, count)  # (P,)
    pos = torch.repeat_interleave(lo, count) + _ragged_arange(count)
    return near_idx.index_select(0, order.index_select(0, pos)), box_idx


def _bev_extents(points: Tensor, boxes: Tensor, margin: float):
    """``(boxes, xyz, ex, ey, ez)``: detached boxes (M, 7) and points (N, 3) in their promoted
    dtype (at least float32), and each box's half extents (M,) of its BEV bounding rectangle
    (the box grown by ``margin`` per side) and of its z range, with the rounding slack."""
    dtype = torch.promote_types(boxes.dtype, points.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    boxes, xyz = boxes.detach().to(dtype), points.detach()[:, :3].to(dtype)
    cos, sin = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    hx = boxes[:, 3] * 0.5 + margin
    hy = boxes[:, 4] * 0.5 + margin
    ex = cos * hx + sin * hy + _PREFILTER_SLACK
    ey = sin * hx + cos * hy + _PREFILTER_SLACK
    ez = boxes[:, 5] * 0.5 + _PREFILTER_SLACK
    return boxes, xyz, ex, ey, ez


def _dense_candidates(points: Tensor, boxes: Tensor, margin: float) -> tuple[Tensor, Tensor]:
    """:func:`box_candidates` for graph capture: every (box, point) pair tested against the
    box's BEV bounding rectangle and z range at once, (M, N) booleans (a superset of the
    exact pairs, as the grid lookup's, without its data-dependent Python steps)."""
    boxes, xyz, ex, ey, ez = _bev_extents(points, boxes, margin)
    near = (((xyz[None, :, 0] - boxes[:, None, 0]).abs() <= ex[:, None])
            & ((xyz[None, :, 1] - boxes[:, None, 1]).abs() <= ey[:, None])
            & ((xyz[None, :, 2] - boxes[:, None, 2]).abs() <= ez[:, None]))  # (M, N)
    box_idx, pt_idx = near.nonzero(as_tuple=True)
    return pt_idx, box_idx


def _ragged_arange(counts: Tensor) -> Tensor:
    """Concatenation of ``arange(c)`` for c in counts (1-D int64)."""
    total = int(counts.sum())
    starts = torch.cumsum(counts, 0) - counts
    return torch.arange(total, device=counts.device) - torch.repeat_interleave(starts, counts)


def points_in_boxes_mask(points: Tensor, boxes: Tensor) -> Tensor:
    """Membership mask, (N, 3+C) points x (M, 7) boxes -> (M, N) bool.

    ``mask[j, i]`` is True when point i is inside box j (faces included, see
    the module docstring for the tolerance).
    """
    pts, bxs = _check(points, boxes, "points_in_boxes_mask")
    mask = torch.zeros(bxs.shape[0], pts.shape[0], dtype=torch.bool, device=pts.device)
    pi, bi = _pairs(pts, bxs)
    mask[bi, pi] = True
    return mask


def points_in_boxes(points: Tensor, boxes: Tensor) -> Tensor:
    """Index of the first box containing each point, or -1; (N, 3+C) x (M, 7) -> (N,) int64."""
    pts, bxs = _check(points, boxes, "points_in_boxes")
    out = torch.full((pts.shape[0],), -1, dtype=torch.int64, device=pts.device)
    pi, bi = _pairs(pts, bxs)
    if pi.numel():
        first = torch.full_like(out, boxes.shape[0])
        first.scatter_reduce_(0, pi, bi, reduce="amin")
        out = torch.where(first < boxes.shape[0], first, out)
    return out
