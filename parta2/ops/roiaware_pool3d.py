"""RoI-aware point cloud feature pooling (Part-A² paper, Sec. "RoI-aware point cloud
feature pooling", eqs. eq_roiaware_pool, eq_roiaware), in plain PyTorch for CPU and CUDA, with autograd to the features.

Each RoI is divided into a fixed ``X x Y x Z`` grid in its canonical frame and the features of
the points inside the RoI are max- or average-pooled per grid cell. Empty cells stay zero and
are reported as empty by an occupancy mask, so two proposals over the same points pool
differently (the point of the paper's operator).

Shapes: R RoIs, N points, C channels, (X, Y, Z) the pooling grid ``out_size``, S = X*Y*Z cells
per RoI, M (RoI, point) pairs with the point inside the RoI, U occupied (RoI, cell) pairs.

Frames. A RoI is a LiDAR box ``(x, y, z, dx, dy, dz, heading)`` as in DESIGN.md §2: (x, y, z) is
the geometric centre, dx the length along the heading, heading the yaw about +z, CCW from +x,
radians. The canonical (local) coordinates ``(lx, ly, lz)`` of a point p are its box-frame
coordinates ``R(-heading) (p - centre)`` (``parta2.geometry.points_to_box_frame``): X' along
the heading (dx), Y' along dy, Z' up (dz).

Membership (the test of OpenPCDet's ``roiaware_pool3d_kernel.cu``, ``check_pt_in_box3d``, with
a centre-based z): a point is in a RoI iff ``|lz| <= dz/2`` and ``|lx| < dx/2 + INSIDE_MARGIN``
and ``|ly| < dy/2 + INSIDE_MARGIN``. Points on the faces are inside. Non-finite points are in
no RoI.

Grid cell of an inside point, per axis (evaluated in the geometry dtype, in this order)::

    ix = clamp(floor((lx + dx/2) * X / dx), 0, X - 1)      (same for iy with dy, Y; iz with dz, Z)

So a point exactly on an inner cell border goes to the upper cell (cells are half-open
``[k, k+1) * dx/X``); a point on the RoI's upper face, or in the margin band beyond it, goes to
the last cell; a point in the margin band below the lower face goes to cell 0.

Pooling. ``mode='max'``: per cell and channel the maximum feature; the gradient goes to the
arg-max point only, and among equal maxima to the **lowest point index** (NaN counts as the
maximum, as in ``torch.amax``). ``mode='avg'``: the mean; the gradient is shared equally among
the cell's points. ``max_points_per_voxel=K`` keeps only the K lowest-index points of each
(RoI, cell) (OpenPCDet keeps ``max_pts_each_voxel - 1`` points in index order; ``None`` keeps
all). No gradient flows to ``rois`` or ``points`` (the cell assignment is piecewise constant).

Work is proportional to the (RoI, point) pairs near RoIs, not R x N x S: the candidates come from
``parta2.geometry.box_candidates`` (points sorted into BEV rows once, each RoI looks up the
points of its bounding rectangle row by row), the exact test runs on those candidates only,
and the reduction is a scatter over the occupied cells. Only the output itself is R x S x C.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from parta2.capture import capturing
from parta2.geometry.boxes import points_to_box_frame
from parta2.geometry.points_in_boxes import box_candidates
from parta2.geometry.sort import lexsort

__all__ = ["INSIDE_MARGIN", "RoIPointPairs", "RoIPoolResult", "roi_point_pairs", "roiaware_pool3d"]

# Tolerance (metres) of the x/y inside test; OpenPCDet roiaware_pool3d_kernel.cu uses 1e-5.
INSIDE_MARGIN = 1e-5

_MODES = ("max", "avg")


class RoIPoolResult(NamedTuple):
    """Output of :func:`roiaware_pool3d`; unpacks as ``pooled, occupied``.

    pooled: (R, X, Y, Z, C) features' dtype, zero in empty cells.
    occupied: (R, X, Y, Z) bool, True where at least one point fell into the cell.
    """

    pooled: torch.Tensor
    occupied: torch.Tensor


class RoIPointPairs(NamedTuple):
    """Every (RoI, point) pair with the point inside the RoI, and its grid cell.

    roi_index: (M,) int64; point_index: (M,) int64; cell: (M, 3) int64 ``(ix, iy, iz)``.
    The order of the pairs is unspecified.
    """

    roi_index: torch.Tensor
    point_index: torch.Tensor
    cell: torch.Tensor


def roiaware_pool3d(
    rois: torch.Tensor,
    points: torch.Tensor,
    features: torch.Tensor,
    out_size: int | Sequence[int] = (14, 14, 14),
    mode: str = "max",
    max_points_per_voxel: int | None = None,
    pairs: RoIPointPairs | None = None,
) -> RoIPoolResult:
    """RoI-aware max / average pooling of point features into each RoI's canonical grid.

    Args:
        rois: (R, 7) float LiDAR boxes ``x, y, z, dx, dy, dz, heading`` (geometric centre);
            finite, with positive sizes.
        points: (N, 3) float point coordinates in the LiDAR frame.
        features: (N, C) float per-point features; the output has their dtype, and gradients
            flow to them.
        out_size: ``(X, Y, Z)`` cells along the RoI's dx, dy, dz (an int means a cube).
        mode: ``'max'`` or ``'avg'``.
        max_points_per_voxel: keep only this many lowest-index points per (RoI, cell);
            ``None`` keeps all.
        pairs: the membership of ``points`` in ``rois`` from :func:`roi_point_pairs` with
            the same ``out_size``, when pooling several feature sets over the same points
            (RoI-aware pooling of part features and backbone features): computed once.

    Returns:
        :class:`RoIPoolResult` ``(pooled (R, X, Y, Z, C), occupied (R, X, Y, Z) bool)``.
        Membership, cell and tie rules: see the module docstring.

    Raises:
        ValueError: naming the offending argument (shape, dtype, device, non-finite or
            non-positive-size RoIs, bad ``out_size`` / ``mode`` / ``max_points_per_voxel``).
    """
    size = _check_out_size(out_size)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if max_points_per_voxel is not None and (
        isinstance(max_points_per_voxel, bool)
        or not isinstance(max_points_per_voxel, int)
        or max_points_per_voxel < 1
    ):
        raise ValueError(
            f"max_points_per_voxel must be a positive int or None, got {max_points_per_voxel!r}"
        )
    _check_rois_points(rois, points)
    if not isinstance(features, torch.Tensor) or features.dim() != 2:
        raise ValueError(f"features must be an (N, C) tensor, got {_describe(features)}")
    if features.shape[0] != points.shape[0]:
        raise ValueError(
            f"features must have one row per point: features {tuple(features.shape)}, "
            f"points {tuple(points.shape)}"
        )
    if not features.is_floating_point():
        raise ValueError(f"features must be a floating-point tensor, got {features.dtype}")
    if features.device != points.device:
        raise ValueError(f"features are on {features.device}, points on {points.device}")

    num_rois, channels = rois.shape[0], features.shape[1]
    cells_per_roi = size[0] * size[1] * size[2]
    if pairs is None:
        roi_idx, pt_idx, cell = _inside_pairs(rois, points, size)
    else:
        roi_idx, pt_idx, cell = pairs
        _check_pairs(roi_idx, pt_idx, cell, num_rois=rois.shape[0], num_points=points.shape[0],
                     size=size)
    lin = roi_idx * cells_per_roi + (cell[:, 0] * size[1] + cell[:, 1]) * size[2] + cell[:, 2]
    if max_points_per_voxel is not None:
        lin, pt_idx = _keep_first_points(lin, pt_idx, max_points_per_voxel)

    num_cells = num_rois * cells_per_roi
    device = features.device
    occupied = torch.zeros(num_cells, dtype=torch.bool, device=device)  # (R*S,)
    occupied[lin] = True
    cell_lin = occupied.nonzero().squeeze(1)  # (U,) occupied cells, ascending
    compact = torch.empty(num_cells, dtype=torch.long, device=device)
    compact[cell_lin] = torch.arange(cell_lin.shape[0], device=device)
    cell_id = compact.index_select(0, lin)  # (M,) in [0, U)
    if mode == "max":
        pooled_u = _max_pool(features, pt_idx, cell_id, cell_lin.shape[0])
    else:
        pooled_u = _avg_pool(features, pt_idx, cell_id, cell_lin.shape[0])
    pooled = features.new_zeros(num_cells, channels)  # (R*S, C)
    pooled.index_put_((cell_lin,), pooled_u)  # in place: no second R*S*C buffer; autograd-aware
    return RoIPoolResult(
        pooled.view(num_rois, *size, channels),  # (R, X, Y, Z, C)
        occupied.view(num_rois, *size),  # (R, X, Y, Z)
    )


def roi_point_pairs(
    rois: torch.Tensor, points: torch.Tensor, out_size: int | Sequence[int] = (14, 14, 14)
) -> RoIPointPairs:
    """All (RoI, point) pairs with the point inside the RoI, and the point's grid cell.

    rois (R, 7), points (N, 3); the membership and cell rules of :func:`roiaware_pool3d`.
    """
    size = _check_out_size(out_size)
    _check_rois_points(rois, points)
    return RoIPointPairs(*_inside_pairs(rois, points, size))


# --------------------------------------------------------------------------- pooling


def _max_pool(features, pt_idx, cell_id, num_occupied):
    """(U, C) per-cell maxima, differentiable via ``gather`` at the arg-max point."""
    num_points, channels = features.shape
    with torch.no_grad():
        feat = features.detach().index_select(0, pt_idx)  # (M, C)
        index = cell_id.unsqueeze(1).expand(-1, channels)  # (M, C)
        vmax = feat.new_zeros(num_occupied, channels).scatter_reduce(
            0, index, feat, "amax", include_self=False
        )  # (U, C)
        is_max = feat == vmax.index_select(0, cell_id)  # (M, C)
        # a NaN is the maximum of its cell (as torch.amax); a cell holds a NaN maximum only
        # where one of its points has NaN, so this is a no-op otherwise
        is_max |= torch.isnan(feat)
        candidate = torch.where(is_max, pt_idx.unsqueeze(1), num_points)  # (M, C)
        argmax = torch.full(
            (num_occupied, channels), num_points, dtype=torch.long, device=features.device
        ).scatter_reduce(0, index, candidate, "amin", include_self=True)  # (U, C)
    return features.gather(0, argmax)  # (U, C); backward: scatter-add to the arg-max rows


def _avg_pool(features, pt_idx, cell_id, num_occupied):
    """(U, C) per-cell means; backward shares each cell's gradient equally (autograd)."""
    channels = features.shape[1]
    feat = features.index_select(0, pt_idx)  # (M, C)
    total = feat.new_zeros(num_occupied, channels).index_add(0, cell_id, feat)  # (U, C)
    count = feat.new_zeros(num_occupied).index_add_(0, cell_id, torch.ones_like(cell_id, dtype=feat.dtype))
    return total / count.unsqueeze(1)


def _keep_first_points(lin, pt_idx, limit):
    """Keep the ``limit`` lowest point indices of every linear cell ``lin`` (M,)."""
    order = lexsort(lin, pt_idx)
    lin, pt_idx = lin[order], pt_idx[order]
    new_group = lin != torch.cat([lin[:1] - 1, lin[:-1]])  # (M,) first pair of each cell
    starts = new_group.nonzero().squeeze(1)
    pos = torch.arange(lin.shape[0], device=lin.device)
    keep = (pos - starts[torch.cumsum(new_group.long(), 0) - 1]) < limit
    return lin[keep], pt_idx[keep]


# --------------------------------------------------------------------------- membership


def _inside_pairs(rois, points, size):
    """(roi_idx (M,), pt_idx (M,), cell (M, 3)) of the points inside each RoI."""
    dtype = torch.promote_types(rois.dtype, points.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    rois = rois.detach().to(dtype)
    xyz = points.detach().to(dtype)
    pt_idx, roi_idx = box_candidates(xyz, rois, INSIDE_MARGIN)  # (M',) each

    lx, ly, lz = points_to_box_frame(xyz.index_select(0, pt_idx), rois, roi_idx).unbind(1)  # (M',)
    sizes = rois[:, 3:6]  # (R, 3)
    hx, hy, hz, dx, dy, dz = torch.cat([sizes * 0.5, sizes], dim=1).t().index_select(1, roi_idx)
    inside = (lz.abs() <= hz) & (lx.abs() < hx + INSIDE_MARGIN) & (ly.abs() < hy + INSIDE_MARGIN)
    keep = inside.nonzero().squeeze(1)  # (M,)
    rows = [roi_idx, pt_idx]
    for local, h, extent, n in ((lx, hx, dx, size[0]), (ly, hy, dy, size[1]), (lz, hz, dz, size[2])):
        rows.append(torch.floor((local + h) * n / extent).long().clamp_(0, n - 1))
    out = torch.stack(rows).index_select(1, keep)  # (5, M): roi, point, ix, iy, iz
    return out[0], out[1], out[2:].t()  # (M,), (M,), (M, 3)


# --------------------------------------------------------------------------- validation


def _check_pairs(roi_idx, pt_idx, cell, num_rois: int, num_points: int, size) -> None:
    """Precomputed pairs must index these RoIs, points and grid."""
    if capturing() or roi_idx.numel() == 0:
        return
    too_big = [int(roi_idx.max()) >= num_rois, int(pt_idx.max()) >= num_points]
    too_big += [int(cell[:, k].max()) >= size[k] for k in range(3)]
    if any(too_big):
        raise ValueError("pairs do not belong to these rois / points / out_size")


def _describe(x) -> str:
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)}"
    return type(x).__name__


def _check_out_size(out_size) -> tuple[int, int, int]:
    if isinstance(out_size, int) and not isinstance(out_size, bool):
        out_size = (out_size,) * 3
    if (
        not isinstance(out_size, Sequence)
        or len(out_size) != 3
        or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in out_size)
    ):
        raise ValueError(f"out_size must be a positive int or three positive ints, got {out_size!r}")
    return tuple(int(n) for n in out_size)


def _check_rois_points(rois, points) -> None:
    if not isinstance(rois, torch.Tensor) or rois.dim() != 2 or rois.shape[1] != 7:
        raise ValueError(f"rois must be an (R, 7) tensor, got {_describe(rois)}")
    if not rois.is_floating_point():
        raise ValueError(f"rois must be a floating-point tensor, got {rois.dtype}")
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) tensor, got {_describe(points)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a floating-point tensor, got {points.dtype}")
    if rois.device != points.device:
        raise ValueError(f"rois are on {rois.device}, points on {points.device}")
    if not capturing() and rois.shape[0]:
        if not bool(torch.isfinite(rois).all()):
            raise ValueError("rois must be finite (found NaN or inf)")
        if not bool((rois[:, 3:6] > 0).all()):
            raise ValueError("rois must have positive sizes dx, dy, dz (found a size <= 0)")
