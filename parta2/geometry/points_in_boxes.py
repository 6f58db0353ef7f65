"""Which LiDAR points lie inside which boxes (DESIGN.md §2 box convention).

Shape shorthand: N points, M boxes, P candidate (point, box) pairs.

A point p is inside box b when, in b's frame ``q = R(-heading) (p - centre)``,
``|q_x| <= dx/2 + eps``, ``|q_y| <= dy/2 + eps`` and ``|q_z| <= dz/2 + eps`` with
``eps = POINT_IN_BOX_EPS`` (1e-5 m): points exactly on a face (and within
10 micrometres of it, which absorbs float32 rounding of coordinates up to
~100 m) count as inside. The test runs in float64.

Speed: points are sorted by x once; each box's candidate points are the x-slab
of its axis-aligned bounding box, found by binary search, then cut to the
AABB's y and z range (cheap, in the input dtype with 1 mm slack), and only the
survivors get the exact test. No Python loop over points or boxes; memory is
bounded by processing boxes in chunks of ``_CHUNK`` slab pairs. Not
differentiable (inputs are detached).
"""

from __future__ import annotations

import torch
from torch import Tensor

from parta2.geometry.boxes import check_boxes, check_points

__all__ = ["points_in_boxes", "points_in_boxes_mask", "points_in_boxes_pairs", "POINT_IN_BOX_EPS"]

# Face tolerance in metres (see module docstring).
POINT_IN_BOX_EPS = 1e-5
# Slack (metres) of the cheap axis-aligned prefilter, far above float32 rounding.
_AABB_SLACK = 1e-3
# (point, box) slab pairs gathered at once.
_CHUNK = 1 << 22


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
    dev = points.device
    N, M = points.shape[0], boxes.shape[0]
    empty = torch.zeros(0, dtype=torch.int64, device=dev)
    if N == 0 or M == 0:
        return empty, empty
    bxs = boxes.double()
    c, s = torch.cos(bxs[:, 6]), torch.sin(bxs[:, 6])
    hx, hy, hz = bxs[:, 3] * 0.5, bxs[:, 4] * 0.5, bxs[:, 5] * 0.5
    # Axis-aligned half extents of the rotated boxes, with slack for the
    # input-dtype prefilter (the exact test below is float64).
    ex = (c.abs() * hx + s.abs() * hy + _AABB_SLACK).to(points.dtype)
    ey = (s.abs() * hx + c.abs() * hy + _AABB_SLACK).to(points.dtype)
    ez = (hz + _AABB_SLACK).to(points.dtype)
    bx, by, bz = (boxes[:, k].contiguous() for k in range(3))
    xs, order = torch.sort(points[:, 0])
    ys, zs = points[:, 1][order], points[:, 2][order]
    lo = torch.searchsorted(xs, bx - ex, side="left")  # (M,) x-slab of each box
    hi = torch.searchsorted(xs, bx + ex, side="right")
    counts = hi - lo
    ends = torch.cumsum(counts, 0)
    ia_list, ib_list = [], []
    box = 0
    while box < M:  # chunks of boxes holding at most _CHUNK slab pairs (>= 1 box)
        base = int(ends[box - 1]) if box else 0
        stop = min(max(int(torch.searchsorted(ends, base + _CHUNK, side="right")), box + 1), M)
        total = int(ends[stop - 1]) - base
        if total:
            bi = torch.repeat_interleave(torch.arange(box, stop, device=dev), counts[box:stop])  # (T,)
            rank = torch.arange(base, base + total, device=dev) - (ends - counts)[bi] + lo[bi]
            near = ((ys[rank] - by[bi]).abs() <= ey[bi]) & ((zs[rank] - bz[bi]).abs() <= ez[bi])
            bi, rank = bi[near], rank[near]
            d = points[order[rank], 0:3].double() - bxs[bi, 0:3]  # (P, 3) exact test in float64
            cb, sb = c[bi], s[bi]
            qx = d[:, 0] * cb + d[:, 1] * sb
            qy = -d[:, 0] * sb + d[:, 1] * cb
            eps = POINT_IN_BOX_EPS
            inside = (
                (qx.abs() <= hx[bi] + eps) & (qy.abs() <= hy[bi] + eps) & (d[:, 2].abs() <= hz[bi] + eps)
            )
            ia_list.append(order[rank[inside]])
            ib_list.append(bi[inside])
        box = stop
    if not ia_list:
        return empty, empty
    return torch.cat(ia_list), torch.cat(ib_list)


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
