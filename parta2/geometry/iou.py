"""Exact rotated bird's-eye-view and 3D IoU of LiDAR boxes (DESIGN.md §2 box convention).

Shape shorthand: N boxes of ``a``, M boxes of ``b``, P candidate pairs, K polygon
vertex slots.

Method. For each pair (A, B) the rectangle of B is expressed in A's box frame
(A becomes the axis-aligned rectangle ``[-dx/2, dx/2] x [-dy/2, dy/2]``) and
clipped by Sutherland-Hodgman against A's four half-planes (two slabs, x then
y, both sides of a slab in one pass), vectorised over all pairs at once: a
polygon is a (P, K+1) pair of x/y tensors plus a vertex count, closed and
padded with its first vertex so that the shoelace sum needs no mask. The
intersection area is the shoelace area of the clipped polygon. Before
clipping, exact shortcuts settle most pairs: the separating-axis test on both
boxes' axes (the AABB of one box in the other's frame) gives 0 for disjoint
pairs, and a box lying inside the other gives its own area.

Precision: everything is computed in float64 (whatever the input dtype) in A's
local frame, so identical boxes give IoU 1 (up to 1e-15), boxes sharing an
edge or a corner give 0 (up to ~1e-16 slivers), and far-from-origin scenes lose
nothing. Zero-area boxes give IoU 0 (never NaN). The result has the inputs'
(promoted) dtype. IoU is not differentiable here (inputs are detached).

Pairwise (N, M) functions first keep only pairs whose bounding circles (and,
for 3D, z-extents) overlap, found on a uniform grid (:func:`candidate_pairs`),
then clip those pairs in chunks of ``_CLIP_CHUNK``; the rest of the matrix is
0. Memory is O(N M) for the output only, never O(N M K).
"""

from __future__ import annotations

import torch
from torch import Tensor

from parta2.capture import capturing
from parta2.geometry.boxes import check_boxes, limit_period, points_to_box_frame

__all__ = [
    "intersection_bev",
    "iou_bev",
    "iou_3d",
    "iou_bev_aligned",
    "iou_3d_aligned",
    "iou_bev_axis_aligned",
    "candidate_pairs",
    "pair_intersection_bev",
    "pair_iou_bev_exceeds",
]

# Pairs clipped per chunk (each chunk allocates ~20 (P, 18) float64 tensors).
_CLIP_CHUNK = 1 << 17
# Candidate (grid-neighbour) pairs gathered at once by candidate_pairs, and rows
# of the dense axis-aligned IoU evaluated at once (x M).
_PREFILTER_CHUNK = 1 << 22
# At most this many grid cells per axis in the candidate-pair grid.
_MAX_CELLS = 1 << 20
# Relative and absolute slack (metres) of the bounding-circle prefilter, so that
# rounding in the input dtype never drops a genuinely overlapping pair.
_PREFILTER_REL = 1e-4
_PREFILTER_ABS = 1e-4


def _check_pair(a: Tensor, b: Tensor, fn: str, aligned: bool) -> tuple[Tensor, Tensor, torch.dtype]:
    """Validate; return detached working copies (at least float32) and the output dtype."""
    check_boxes(a, fn, "a")
    check_boxes(b, fn, "b")
    if a.device != b.device:
        raise ValueError(f"{fn}: arguments 'a' and 'b' must be on one device, got {a.device} and {b.device}")
    if aligned and a.shape[0] != b.shape[0]:
        raise ValueError(f"{fn}: arguments 'a' and 'b' must have the same N, got {a.shape[0]} and {b.shape[0]}")
    return _work(a), _work(b), torch.promote_types(a.dtype, b.dtype)


def _work(t: Tensor) -> Tensor:
    """No autograd through IoU / NMS; half precision is upcast (the prefilter slack needs >= float32)."""
    t = t.detach()
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


# --------------------------------------------------------------------------- clipping core


def _clip_slab(c: Tensor, o: Tensor, n: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Clip closed polygons to the slab ``-h <= c <= h`` (Sutherland-Hodgman, both sides at once).

    Args:
        c, o: (P, K+1) the clipped coordinate and the other one; vertex slots
            ``>= n`` (including the closing column K) repeat vertex 0, so edge i
            runs from column i to column i+1.
        n: (P,) vertex counts; h: (P,) half widths (>= 0).

    Returns:
        ``(c', o', n')`` in the same closed layout with K' = max(n') slots.
    """
    P, K1 = c.shape
    K = K1 - 1
    cc, cn = c[:, :-1], c[:, 1:]  # (P, K) edge start / end
    oc, on = o[:, :-1], o[:, 1:]
    hh = h[:, None]
    valid = torch.arange(K, device=c.device)[None, :] < n[:, None]
    lo_c, lo_n = cc >= -hh, cn >= -hh
    hi_c, hi_n = cc <= hh, cn <= hh
    keep = valid & lo_c & hi_c
    x_lo = valid & (lo_c != lo_n)  # edge crosses c = -h
    x_hi = valid & (hi_c != hi_n)  # edge crosses c = +h
    any_x = x_lo | x_hi
    d = torch.where(any_x, cn - cc, torch.ones_like(cc))
    do = on - oc
    o_lo = oc + (-hh - cc) / d * do
    o_hi = oc + (hh - cc) / d * do
    first_lo = x_lo & (~x_hi | (d > 0))  # the crossing met first along the edge
    hb = hh.expand(P, K)
    out_c = torch.stack([cc, torch.where(first_lo, -hb, hb), torch.where(first_lo, hb, -hb)], 2)
    out_o = torch.stack([oc, torch.where(first_lo, o_lo, o_hi), torch.where(first_lo, o_hi, o_lo)], 2)
    out_m = torch.stack([keep, any_x, x_lo & x_hi], 2)  # (P, K, 3) slot order along the edge
    out_c, out_o, out_m = out_c.view(P, 3 * K), out_o.view(P, 3 * K), out_m.view(P, 3 * K)
    n_new = out_m.sum(dim=1)
    if capturing():  # no data-dependent width: each slab adds <= 4 vertices
        k_new = K + 4
    else:
        k_new = max(int(n_new.max()), 1) if P else 1
    dump = k_new + 1
    pos = torch.where(out_m, torch.cumsum(out_m, dim=1) - 1, torch.full_like(n_new[:, None], dump))
    qc = c.new_zeros(P, k_new + 2).scatter_(1, pos, out_c)[:, : k_new + 1]
    qo = o.new_zeros(P, k_new + 2).scatter_(1, pos, out_o)[:, : k_new + 1]
    pad = torch.arange(k_new + 1, device=c.device)[None, :] >= n_new[:, None]
    qc = torch.where(pad, qc[:, :1], qc)
    qo = torch.where(pad, qo[:, :1], qo)
    return qc, qo, n_new




def _corners_in_frame(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """BEV corners of ``b`` (CCW) in the frame of ``a``; (P, 7) float64 each -> 2 x (P, 4)."""
    centre = points_to_box_frame(b[:, 0:3], a)  # (P, 3) b's centre in a's frame
    cx, cy = centre[:, 0], centre[:, 1]
    rel = b[:, 6] - a[:, 6]
    cr, sr = torch.cos(rel)[:, None], torch.sin(rel)[:, None]  # (P, 1)
    hx, hy = b[:, 3:4] * 0.5, b[:, 4:5] * 0.5
    # corner signs (+-, ++, -+, --): CCW; built from ops, as a tensor constant cannot live in
    # an exported loop body (NMS)
    ux = torch.cat([hx, hx, -hx, -hx], dim=1)  # (P, 4)
    uy = torch.cat([-hy, hy, hy, -hy], dim=1)
    return cx[:, None] + ux * cr - uy * sr, cy[:, None] + ux * sr + uy * cr


def _aabb_overlap(px: Tensor, py: Tensor, hx: Tensor, hy: Tensor) -> tuple[Tensor, Tensor]:
    """Area of [-hx, hx] x [-hy, hy] ∩ AABB(px, py), and whether the polygon lies inside it."""
    x0, x1 = px.amin(dim=1), px.amax(dim=1)
    y0, y1 = py.amin(dim=1), py.amax(dim=1)
    w = (torch.minimum(x1, hx) - torch.maximum(x0, -hx)).clamp_min(0)
    h = (torch.minimum(y1, hy) - torch.maximum(y0, -hy)).clamp_min(0)
    inside = (x0 >= -hx) & (x1 <= hx) & (y0 >= -hy) & (y1 <= hy)
    return w * h, inside


def _clip_area(px: Tensor, py: Tensor, hx: Tensor, hy: Tensor) -> Tensor:
    """Shoelace area of CCW quads (P, 4) clipped to ``[-hx, hx] x [-hy, hy]`` -> (P,)."""
    px = torch.cat([px, px[:, :1]], dim=1)  # (P, 5) closed
    py = torch.cat([py, py[:, :1]], dim=1)
    n = torch.full((px.shape[0],), 4, dtype=torch.int64, device=px.device)
    px, py, n = _clip_slab(px, py, n, hx)
    py, px, n = _clip_slab(py, px, n, hy)
    return 0.5 * (px[:, :-1] * py[:, 1:] - px[:, 1:] * py[:, :-1]).sum(dim=1)


def _intersection_f64(
    a: Tensor, b: Tensor, iou_at_most: Tensor | None = None
) -> tuple[Tensor, Tensor | None]:
    """BEV intersection area of box pairs ``a[i]``, ``b[i]``; (P, 7) float64 each -> (P,).

    Cheap exact shortcuts first: the separating-axis test on both boxes' axes
    (AABB of one box in the other's frame) gives 0 for disjoint pairs, and a box
    whose corners all lie in the other gives its own area; only the remaining
    pairs are clipped. With ``iou_at_most`` (P,) given (NMS), pairs whose IoU
    upper bound (from those AABB overlaps) is <= it are not clipped either:
    they are returned flagged in the second output (their area is then only an
    upper bound).
    """
    bx, by = _corners_in_frame(a, b)  # b in a's frame
    ax, ay = _corners_in_frame(b, a)  # a in b's frame
    hxa, hya, hxb, hyb = a[:, 3] * 0.5, a[:, 4] * 0.5, b[:, 3] * 0.5, b[:, 4] * 0.5
    ub_a, b_in_a = _aabb_overlap(bx, by, hxa, hya)
    ub_b, a_in_b = _aabb_overlap(ax, ay, hxb, hyb)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    ub = torch.minimum(torch.minimum(ub_a, ub_b), torch.minimum(area_a, area_b))
    inter = torch.where(b_in_a, area_b, torch.where(a_in_b, area_a, torch.zeros_like(area_a)))
    todo = (ub > 0) & ~b_in_a & ~a_in_b
    skipped = None
    if iou_at_most is not None:
        skipped = todo & (_ratio(ub, area_a, area_b) <= iou_at_most)
        inter = torch.where(skipped, ub, inter)
        todo = todo & ~skipped
    idx = todo.nonzero(as_tuple=True)[0]
    if capturing() or idx.numel():
        area = _clip_area(bx[idx], by[idx], hxa[idx], hya[idx])
        inter[idx] = torch.minimum(area.clamp_min(0), ub[idx])
    return inter, skipped


def pair_intersection_bev(a: Tensor, b: Tensor) -> Tensor:
    """BEV intersection areas of aligned pairs, (P, 7) x (P, 7) -> (P,) float64, chunked.

    No validation (internal helper for iou / nms); inputs any float dtype.
    """
    out = torch.empty(a.shape[0], dtype=torch.float64, device=a.device)
    for s in range(0, a.shape[0], _CLIP_CHUNK):
        out[s : s + _CLIP_CHUNK] = _intersection_f64(
            a[s : s + _CLIP_CHUNK].double(), b[s : s + _CLIP_CHUNK].double()
        )[0]
    return out


def pair_iou_bev_exceeds(a: Tensor, b: Tensor, threshold: Tensor | float) -> Tensor:
    """Whether the BEV IoU of aligned pairs exceeds ``threshold``: (P, 7) x (P, 7) -> (P,) bool.

    Exactly ``iou > threshold``, but pairs whose IoU upper bound is <= the
    threshold are never clipped. ``threshold`` is a float or a (P,) tensor.
    Internal helper for NMS; no validation.
    """
    if capturing():  # one chunk: no loop over a data-dependent count
        pa, pb = a.double(), b.double()
        thr_all = (torch.full((a.shape[0],), float(threshold), dtype=torch.float64, device=a.device)
                   if not isinstance(threshold, Tensor) else threshold.double())
        inter, skipped = _intersection_f64(pa, pb, iou_at_most=thr_all)
        return (_ratio(inter, pa[:, 3] * pa[:, 4], pb[:, 3] * pb[:, 4]) > thr_all) & ~skipped
    thr_all = torch.as_tensor(threshold, dtype=torch.float64, device=a.device).expand(a.shape[0])
    out = torch.empty(a.shape[0], dtype=torch.bool, device=a.device)
    for s in range(0, a.shape[0], _CLIP_CHUNK):
        pa, pb = a[s : s + _CLIP_CHUNK].double(), b[s : s + _CLIP_CHUNK].double()
        thr = thr_all[s : s + _CLIP_CHUNK]
        inter, skipped = _intersection_f64(pa, pb, iou_at_most=thr)
        iou = _ratio(inter, pa[:, 3] * pa[:, 4], pb[:, 3] * pb[:, 4])
        out[s : s + _CLIP_CHUNK] = (iou > thr) & ~skipped
    return out


def _z_overlap(a: Tensor, b: Tensor) -> Tensor:
    """Overlap length along z of aligned pairs (P, 7) -> (P,)."""
    top = torch.minimum(a[:, 2] + a[:, 5] * 0.5, b[:, 2] + b[:, 5] * 0.5)
    bot = torch.maximum(a[:, 2] - a[:, 5] * 0.5, b[:, 2] - b[:, 5] * 0.5)
    return (top - bot).clamp_min(0)


def _ratio(inter: Tensor, area_a: Tensor, area_b: Tensor) -> Tensor:
    union = area_a + area_b - inter
    ok = union > 0
    return torch.where(ok, inter / torch.where(ok, union, torch.ones_like(union)), torch.zeros_like(union))


# --------------------------------------------------------------------------- candidate pairs


def candidate_pairs(a: Tensor, b: Tensor, use_z: bool = False) -> tuple[Tensor, Tensor]:
    """Index pairs (i, j) whose BEV bounding circles (and z-extents if ``use_z``) overlap.

    A conservative prefilter: every pair with positive intersection is returned
    (plus some that do not intersect). ``a`` (N, 7), ``b`` (M, 7), not validated.
    Uses a uniform grid of cell size 2 x the largest bounding radius: ``b`` is
    sorted by cell once, each box of ``a`` reads the 3 x 3 cells around it as
    three contiguous runs (binary search), and only those pairs get the exact
    circle test. Cost O((N + M) log M + neighbour pairs), never a dense (N, M).

    Returns:
        ``(ia, ib)``: (P,) int64 each, grouped by ascending ``ia``.
    """
    N, M = a.shape[0], b.shape[0]
    dev = a.device
    empty = torch.zeros(0, dtype=torch.int64, device=dev)
    if N == 0 or M == 0:
        return empty, empty
    ax, ay, bx, by = a[:, 0].contiguous(), a[:, 1].contiguous(), b[:, 0].contiguous(), b[:, 1].contiguous()
    ra = 0.5 * torch.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * torch.hypot(b[:, 3], b[:, 4])
    cell = float(torch.maximum(ra.max(), rb.max())) * 2 * (1 + _PREFILTER_REL) + _PREFILTER_ABS
    x0, x1 = float(torch.minimum(ax.min(), bx.min())), float(torch.maximum(ax.max(), bx.max()))
    y0, y1 = float(torch.minimum(ay.min(), by.min())), float(torch.maximum(ay.max(), by.max()))
    cell = max(cell, (x1 - x0) / _MAX_CELLS, (y1 - y0) / _MAX_CELLS)  # keys stay far below 2^63
    x0, y0 = x0 - cell, y0 - cell
    ny = int((y1 - y0) / cell) + 3
    gxb = torch.floor((bx - x0) / cell).long()
    gyb = torch.floor((by - y0) / cell).long()
    keys, order = torch.sort(gxb * ny + gyb)
    gxa = torch.floor((ax - x0) / cell).long()
    gya = torch.floor((ay - y0) / cell).long()
    col = (gxa[:, None] + torch.arange(-1, 2, device=dev)[None, :]) * ny  # (N, 3) cell columns
    lo = torch.searchsorted(keys, col + gya[:, None] - 1, side="left")  # (N, 3) run starts
    hi = torch.searchsorted(keys, col + gya[:, None] + 1, side="right")
    row_ends = torch.cumsum((hi - lo).sum(dim=1), 0)  # (N,) pairs up to each row of a
    ia_list, ib_list = [], []
    row = 0
    while row < N:  # chunks of rows holding at most _PREFILTER_CHUNK pairs (>= 1 row)
        base = int(row_ends[row - 1]) if row else 0
        stop = int(torch.searchsorted(row_ends, base + _PREFILTER_CHUNK, side="right"))
        stop = min(max(stop, row + 1), N)
        lo_c, hi_c = lo[row:stop].reshape(-1), hi[row:stop].reshape(-1)
        counts = hi_c - lo_c
        total = int(row_ends[stop - 1]) - base
        if total:
            run = torch.repeat_interleave(torch.arange(counts.numel(), device=dev), counts)  # (T,)
            rank = torch.arange(total, device=dev) - (torch.cumsum(counts, 0) - counts)[run] + lo_c[run]
            ia = run // 3 + row
            ib = order[rank]
            dx = ax[ia] - bx[ib]
            dy = ay[ia] - by[ib]
            reach = (ra[ia] + rb[ib]) * (1 + _PREFILTER_REL) + _PREFILTER_ABS
            hit = dx * dx + dy * dy <= reach * reach
            if use_z:
                dz = (a[:, 2][ia] - b[:, 2][ib]).abs()
                hit &= dz <= (a[:, 5][ia] + b[:, 5][ib]) * 0.5 * (1 + _PREFILTER_REL) + _PREFILTER_ABS
            ia_list.append(ia[hit])
            ib_list.append(ib[hit])
        row = stop
    if not ia_list:
        return empty, empty
    return torch.cat(ia_list), torch.cat(ib_list)


# --------------------------------------------------------------------------- public API


def intersection_bev(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise BEV intersection area (m^2) of rotated boxes, (N, 7) x (M, 7) -> (N, M)."""
    a, b, dtype = _check_pair(a, b, "intersection_bev", aligned=False)
    out = torch.zeros(a.shape[0], b.shape[0], dtype=dtype, device=a.device)
    ia, ib = candidate_pairs(a, b)
    if ia.numel():
        out[ia, ib] = pair_intersection_bev(a[ia], b[ib]).to(dtype)
    return out


def _pairwise(a: Tensor, b: Tensor, fn: str, three_d: bool) -> Tensor:
    a, b, dtype = _check_pair(a, b, fn, aligned=False)
    out = torch.zeros(a.shape[0], b.shape[0], dtype=dtype, device=a.device)
    ia, ib = candidate_pairs(a, b, use_z=three_d)
    if ia.numel() == 0:
        return out
    pa, pb = a[ia].double(), b[ib].double()
    inter = pair_intersection_bev(pa, pb)
    if three_d:
        inter = inter * _z_overlap(pa, pb)
        size_a, size_b = pa[:, 3] * pa[:, 4] * pa[:, 5], pb[:, 3] * pb[:, 4] * pb[:, 5]
    else:
        size_a, size_b = pa[:, 3] * pa[:, 4], pb[:, 3] * pb[:, 4]
    out[ia, ib] = _ratio(inter, size_a, size_b).to(dtype)
    return out


def iou_bev(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise exact rotated BEV IoU, (N, 7) x (M, 7) -> (N, M) in [0, 1].

    Device follows the inputs, dtype is their promotion. Zero-area boxes give 0.
    """
    return _pairwise(a, b, "iou_bev", three_d=False)


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise exact 3D IoU of boxes rotated about z, (N, 7) x (M, 7) -> (N, M).

    Intersection volume = rotated BEV intersection area x z-overlap. Zero-volume
    boxes give 0.
    """
    return _pairwise(a, b, "iou_3d", three_d=True)


def _aligned(a: Tensor, b: Tensor, fn: str, three_d: bool) -> Tensor:
    a, b, dtype = _check_pair(a, b, fn, aligned=True)
    pa, pb = a.double(), b.double()
    inter = pair_intersection_bev(pa, pb)
    if three_d:
        inter = inter * _z_overlap(pa, pb)
        size_a, size_b = pa[:, 3] * pa[:, 4] * pa[:, 5], pb[:, 3] * pb[:, 4] * pb[:, 5]
    else:
        size_a, size_b = pa[:, 3] * pa[:, 4], pb[:, 3] * pb[:, 4]
    return _ratio(inter, size_a, size_b).to(dtype)


def iou_bev_aligned(a: Tensor, b: Tensor) -> Tensor:
    """Exact rotated BEV IoU of matching rows, (N, 7) x (N, 7) -> (N,)."""
    return _aligned(a, b, "iou_bev_aligned", three_d=False)


def iou_3d_aligned(a: Tensor, b: Tensor) -> Tensor:
    """Exact 3D IoU of matching rows, (N, 7) x (N, 7) -> (N,)."""
    return _aligned(a, b, "iou_3d_aligned", three_d=True)


def _nearest_axis_bev(boxes: Tensor) -> Tensor:
    """Snap headings to the nearest axis: (N, 7) -> (N, 4) ``x1, y1, x2, y2`` (OpenPCDet)."""
    rot = limit_period(boxes[:, 6], 0.5, torch.pi).abs()  # [0, pi/2]
    swap = rot > torch.pi / 4
    dx = torch.where(swap, boxes[:, 4], boxes[:, 3])
    dy = torch.where(swap, boxes[:, 3], boxes[:, 4])
    x, y = boxes[:, 0], boxes[:, 1]
    return torch.stack([x - dx / 2, y - dy / 2, x + dx / 2, y + dy / 2], dim=1)


def iou_bev_axis_aligned(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise BEV IoU after snapping each box to its nearest axis, (N, 7) x (M, 7) -> (N, M).

    A box whose heading is within 45 deg of the y axis (|heading mod pi| > pi/4)
    has dx and dy swapped, then boxes are compared as axis-aligned rectangles
    (OpenPCDet's ``boxes3d_nearest_bev_iou``, used for anchor assignment).
    """
    a, b, dtype = _check_pair(a, b, "iou_bev_axis_aligned", aligned=False)
    work = torch.promote_types(a.dtype, b.dtype)
    ra, rb = _nearest_axis_bev(a.to(work)), _nearest_axis_bev(b.to(work))
    out = torch.empty(a.shape[0], b.shape[0], dtype=dtype, device=a.device)
    area_b = (rb[:, 2] - rb[:, 0]) * (rb[:, 3] - rb[:, 1])
    rows = max(1, _PREFILTER_CHUNK // max(b.shape[0], 1))
    for s in range(0, a.shape[0], rows):
        r = ra[s : s + rows, None, :]  # (rows, 1, 4)
        w = (torch.minimum(r[..., 2], rb[None, :, 2]) - torch.maximum(r[..., 0], rb[None, :, 0])).clamp_min(0)
        h = (torch.minimum(r[..., 3], rb[None, :, 3]) - torch.maximum(r[..., 1], rb[None, :, 1])).clamp_min(0)
        area_a = ((r[..., 2] - r[..., 0]) * (r[..., 3] - r[..., 1]))  # (rows, 1)
        out[s : s + rows] = _ratio(w * h, area_a, area_b[None, :]).to(dtype)
    return out
