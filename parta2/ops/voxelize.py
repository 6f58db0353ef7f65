"""Mean-feature voxelisation (vectorised torch, CPU and CUDA).

Shape shorthand: N points, C point channels (x, y, z, intensity, ...),
V voxels. Voxel coordinates are integer ``(z, y, x)`` grid indices with
``index = floor((p - range_min) / voxel_size)``; the grid is
``(nz, ny, nx) = round((range_max - range_min) / voxel_size)``.

Rules (fixed, so that a run is reproducible):

* A point belongs to the grid iff ``0 <= index < grid`` on every axis
  (the lower range bound is inclusive, the upper exclusive; NaN points
  belong nowhere).
* A voxel's feature is the mean of its **first** ``max_points_per_voxel``
  points in input order (the "hard voxelisation" of spconv / mmcv /
  OpenPCDet); training shuffles the points beforehand, so these are a random
  subset there.
* With more than ``max_voxels`` occupied voxels:

  - ``generator`` given (training): a uniformly random subset of
    ``max_voxels`` voxels, drawn with ``torch.randperm(generator=...)``;
  - ``generator`` None (test): the ``max_voxels`` voxels whose first point
    comes earliest in input order (spconv's rule: deterministic).

* Output voxels are sorted by their linear key ``(z * ny + y) * nx + x``,
  i.e. lexicographically by ``(z, y, x)``, whatever the input order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from parta2.capture import capturing
from parta2.geometry.sort import stable_argsort

__all__ = ["VoxelizeResult", "voxelize", "voxel_centers", "grid_shape"]


@dataclass
class VoxelizeResult:
    """The voxels of one point cloud.

    Attributes:
        features: (V, C) mean of the voxel's (at most ``max_points_per_voxel``) points,
            dtype of the input points.
        coords: (V, 3) int64 ``(z, y, x)`` grid indices, sorted lexicographically.
        num_points: (V,) int64 points averaged into each voxel (1..max_points_per_voxel).
    """

    features: Tensor
    coords: Tensor
    num_points: Tensor

    def __len__(self) -> int:
        return int(self.coords.shape[0])


def grid_shape(
    voxel_size: Sequence[float], point_cloud_range: Sequence[float]
) -> tuple[int, int, int]:
    """(nx, ny, nz) voxels per axis (rounded to the nearest integer)."""
    r = [float(v) for v in point_cloud_range]
    return tuple(  # type: ignore[return-value]
        int(round((r[i + 3] - r[i]) / float(voxel_size[i]))) for i in range(3)
    )


def voxel_centers(
    coords: Tensor, voxel_size: Sequence[float], point_cloud_range: Sequence[float],
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """LiDAR xyz of voxel centres.

    Args:
        coords: (V, 3) integer ``(z, y, x)`` indices (or (V, 4) ``(b, z, y, x)``:
            the last three columns are used).
    Returns:
        (V, 3) ``x, y, z`` of each voxel's centre, in ``dtype``, on ``coords.device``.
    """
    zyx = coords[:, -3:]
    xyz = zyx.flip(1).to(dtype)  # (V, 3) x, y, z indices
    size = torch.as_tensor([float(v) for v in voxel_size], dtype=dtype, device=coords.device)
    lo = torch.as_tensor([float(r) for r in point_cloud_range[:3]], dtype=dtype,
                         device=coords.device)
    return (xyz + 0.5) * size + lo


def voxelize(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points_per_voxel: int = 5,
    max_voxels: int = 40000,
    generator: torch.Generator | None = None,
) -> VoxelizeResult:
    """Group points into voxels and average their features (see the module rules).

    Args:
        points: (N, C) float, columns 0..2 are LiDAR x, y, z.
        voxel_size: (3,) ``(vx, vy, vz)`` metres.
        point_cloud_range: (6,) ``(x0, y0, z0, x1, y1, z1)`` metres.
        max_points_per_voxel: points averaged per voxel (the first ones in input order).
        max_voxels: voxel cap.
        generator: training RNG for the voxel subset when over the cap (any device;
            None -> deterministic first-come rule).
    Returns:
        :class:`VoxelizeResult` on ``points.device``.
    """
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, C>=3), got {tuple(points.shape)}")
    if max_points_per_voxel < 1 or max_voxels < 0:
        raise ValueError("max_points_per_voxel must be >= 1 and max_voxels >= 0")
    device = points.device
    nx, ny, nz = grid_shape(voxel_size, point_cloud_range)
    grid = torch.tensor([nx, ny, nz], device=device)
    # index arithmetic in float64 so that float32 points on a bound land as numpy would
    size = torch.tensor([float(v) for v in voxel_size], dtype=torch.float64, device=device)
    lo = torch.tensor([float(r) for r in point_cloud_range[:3]], dtype=torch.float64, device=device)
    idx_f = torch.floor((points[:, :3].to(torch.float64) - lo) / size)  # (N, 3) x, y, z
    inside = ((idx_f >= 0) & (idx_f < grid)).all(dim=1)  # NaN compares False -> dropped
    point_ids = torch.nonzero(inside).squeeze(1)  # (N',) indices into points, ascending
    idx = idx_f[point_ids].long()  # (N', 3)
    key = (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0]  # (N',) linear (z, y, x) key

    # stable: the points of one voxel keep their input order
    order = stable_argsort(key, nx * ny * nz - 1)
    key_sorted = key[order]
    point_ids = point_ids[order]
    # runs of equal keys (written without unique_consecutive / bincount, which neither
    # torch.export nor ONNX can capture with data-dependent sizes; same result)
    first = key_sorted != torch.cat([key_sorted[:1] - 1, key_sorted[:-1]])  # (N',)
    starts = torch.nonzero(first).squeeze(1)  # (V0,) first sorted position of each voxel
    inverse = torch.cumsum(first.long(), 0) - 1  # (N',) voxel of each sorted point
    vox_idx = idx[order[starts]]  # (V0, 3) x, y, z (not decoded from the key: OpenVINO
    # divides integers above 2**24 inexactly, and KITTI's grid has 92 M cells)
    rank = torch.arange(key_sorted.shape[0], device=device) - starts[inverse]  # (N',)
    exporting = capturing()
    num_vox = starts.shape[0] if exporting else int(starts.shape[0])

    keep_vox = None
    if generator is not None and num_vox > max_voxels:
        perm = torch.randperm(num_vox, generator=generator, device=generator.device)
        keep_vox = perm[:max_voxels].to(device).sort().values
    elif generator is None and (exporting or num_vox > max_voxels):
        first_point = point_ids[starts]  # (V0,) earliest input index of each voxel
        keep_vox = torch.argsort(first_point)[:max_voxels].sort().values

    take = rank < max_points_per_voxel
    vox_of_point = inverse
    if keep_vox is not None:
        remap = torch.full((num_vox,), -1, dtype=torch.long, device=device)
        remap[keep_vox] = torch.arange(keep_vox.shape[0], device=device)
        vox_of_point = remap[inverse]
        take &= vox_of_point >= 0
        vox_idx = vox_idx[keep_vox]
        num_vox = keep_vox.shape[0]
    seg = vox_of_point[take]  # (N'',) voxel of each averaged point
    feats = points[point_ids[take]]  # (N'', C)

    acc = torch.float64 if points.dtype == torch.float64 else torch.float32
    sums = torch.zeros((num_vox, points.shape[1]), dtype=acc, device=device)
    sums.index_add_(0, seg, feats.to(sums.dtype))
    num_points = torch.zeros(num_vox, dtype=torch.int64, device=device)
    num_points.index_add_(0, seg, torch.ones_like(seg))  # (V,)
    features = (sums / num_points.clamp(min=1).unsqueeze(1).to(sums.dtype)).to(points.dtype)

    coords = vox_idx.flip(1)  # (V, 3) z, y, x
    return VoxelizeResult(features=features, coords=coords, num_points=num_points)
