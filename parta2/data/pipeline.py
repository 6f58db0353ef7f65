"""Frame -> Batch: camera-FOV crop, range crop, voxelisation, collation.

Shape shorthand: B frames, N points, M GT boxes, V voxels (all frames).

The order of a training sample (``KittiDataset`` drives it):
load -> :func:`fov_mask` crop (original sensor frame, needs the calibration)
-> GT sampling -> flip / rotation / scaling -> :func:`crop_frame` (range crop
of the points, and of the GT boxes in training) -> point shuffle ->
:func:`collate` (voxelise every frame, stack, pad GT).

Voxel grid: ``spatial_shape`` is the exact grid ``(D, H, W) = (nz, ny, nx)``
of ``point_cloud_range / voxel_size`` — (40, 1600, 1408) for the defaults.
OpenPCDet's data layer produces the same grid and its sparse backbone adds 1
in z (41) so that the three stride-2 convolutions (kernel 3, padding (1,1,1), the last
(0,1,1)) and the ``(3,1,1)``-kernel BEV conv leave a z size of 2 at stride 8
(``41 -> 21 -> 11 -> 5 -> 2``); that padding is the backbone's business, so it
happens there (``spatial_shape[0] + 1``), not here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from parta2.data.config import DataConfig
from parta2.geometry import points_in_boxes
from parta2.ops.voxelize import VoxelizeResult, voxel_centers, voxelize
from parta2.structures import Batch, Frame

__all__ = [
    "box_owner",
    "fov_mask",
    "range_mask",
    "boxes_in_range_mask",
    "crop_frame",
    "voxelize_frame",
    "collate",
]


def box_owner(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``parta2.geometry.points_in_boxes`` for numpy frames (float32 coordinates).

    Args:
        points: (N, 3+C) LiDAR points; boxes: (M, 7) LiDAR boxes.
    Returns:
        (N,) int64 index of the first box containing each point, -1 for none.
    """
    if len(points) == 0 or len(boxes) == 0:
        return np.full(len(points), -1, dtype=np.int64)
    xyz = torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float32))
    return points_in_boxes(xyz, torch.from_numpy(np.asarray(boxes, np.float32))).numpy()


def fov_mask(points: np.ndarray, calib, image_size: tuple[int, int]) -> np.ndarray:
    """Points that project inside image_2 with positive depth.

    Args:
        points: (N, 3+C) LiDAR points.
        calib: a ``parta2.data.kitti.Calibration`` (``lidar_to_image``).
        image_size: (height, width) pixels.
    Returns:
        (N,) bool.
    """
    if len(points) == 0:
        return np.zeros((0,), dtype=bool)
    # torch float64 (the calibration accepts both): torch's thread setting applies, where
    # numpy's BLAS threads thrash on a busy machine (a DataLoader worker uses one torch thread)
    xyz = torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float64))
    uv, depth = calib.lidar_to_image(xyz)
    h, w = image_size
    mask = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (depth > 0)
    return np.asarray(mask)


def range_mask(points: np.ndarray, point_cloud_range: Sequence[float]) -> np.ndarray:
    """(N,) bool: ``lo <= xyz < hi`` per axis (the voxeliser's rule)."""
    r = np.asarray(point_cloud_range, dtype=np.float64)
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    return ((xyz >= r[:3]) & (xyz < r[3:])).all(axis=1)


def boxes_in_range_mask(boxes: np.ndarray, point_cloud_range: Sequence[float]) -> np.ndarray:
    """(M,) bool: box centre inside ``point_cloud_range`` (inclusive), as OpenPCDet's
    ``mask_boxes_outside_range_numpy`` on centres."""
    r = np.asarray(point_cloud_range, dtype=np.float64)
    c = np.asarray(boxes[:, :3], dtype=np.float64)
    return ((c >= r[:3]) & (c <= r[3:])).all(axis=1)


def crop_frame(frame: Frame, cfg: DataConfig, training: bool) -> Frame:
    """Keep the points inside ``cfg.point_cloud_range``; in training with
    ``cfg.filter_gt_outside_range`` also drop GT boxes whose centre is outside it
    (at test every box is kept: evaluation sees the full labels)."""
    keep = range_mask(frame.points, cfg.point_cloud_range)
    out = dataclasses.replace(frame, points=frame.points[keep])
    if training and cfg.filter_gt_outside_range and len(frame.gt_boxes):
        out = out.select_boxes(boxes_in_range_mask(frame.gt_boxes, cfg.point_cloud_range))
    return out


def voxelize_frame(
    points: np.ndarray | torch.Tensor,
    cfg: DataConfig,
    training: bool,
    generator: torch.Generator | None = None,
) -> VoxelizeResult:
    """``parta2.ops.voxelize`` with the config's grid and the mode's voxel cap.

    ``generator`` (training only) draws the kept voxels when over the cap; None
    keeps the voxels of the earliest points (deterministic; a shuffled training
    frame makes that a random subset anyway).
    """
    pts = points
    if isinstance(points, np.ndarray):
        pts = torch.from_numpy(np.ascontiguousarray(points))
    return voxelize(
        pts,
        cfg.voxel_size,
        cfg.point_cloud_range,
        max_points_per_voxel=cfg.max_points_per_voxel,
        max_voxels=cfg.max_voxels(training),
        generator=generator if training else None,
    )


def collate(
    frames: Sequence[Frame | None],
    cfg: DataConfig,
    training: bool,
    generator: torch.Generator | None = None,
    keep_frames: bool | None = None,
) -> Batch:
    """Voxelise and stack frames into a :class:`~parta2.structures.Batch` (CPU tensors).

    Args:
        frames: B frames (already cropped, augmented); ``None`` entries (frames a
            dataset skipped as bad) are dropped.
        cfg: the data config (grid, voxel caps).
        training: picks ``max_voxels_train`` and lets ``generator`` sample voxels.
        generator: torch RNG for the training voxel subset, used for the frames in
            order (None: the deterministic first-come rule).
        keep_frames: store the frames in ``Batch.frames`` (default: only when not
            training — evaluation needs ``annos``; training would ship the points twice).
    Returns:
        Batch with ``voxel_features (V, 4)`` float32 mean ``x, y, z, intensity``,
        ``voxel_coords (V, 4)`` int64 ``(b, z, y, x)`` (per frame sorted by
        ``(z, y, x)``, frames in order), ``voxel_num_points (V,)``,
        ``voxel_centers (V, 3)`` float32 LiDAR xyz, ``gt_boxes (B, Mmax, 7)`` and
        ``gt_labels (B, Mmax)`` zero-padded with ``Mmax = max(1, max_b M_b)`` (a
        padded slot has label 0), ``spatial_shape (D, H, W)`` the exact grid.
    Raises:
        ValueError: no frame left.
    """
    frames = [f for f in frames if f is not None]
    if not frames:
        raise ValueError("collate: no frames (every frame of the batch was skipped)")
    keep_frames = (not training) if keep_frames is None else keep_frames
    feats, coords, nums = [], [], []
    for b, frame in enumerate(frames):
        vox = voxelize_frame(frame.points.astype(np.float32, copy=False), cfg, training, generator)
        feats.append(vox.features)
        coords.append(torch.cat([torch.full_like(vox.coords[:, :1], b), vox.coords], dim=1))
        nums.append(vox.num_points)
    voxel_coords = torch.cat(coords)  # (V, 4) b, z, y, x
    batch_size = len(frames)
    max_gt = max(1, max(len(f.gt_boxes) for f in frames))
    gt_boxes = torch.zeros((batch_size, max_gt, 7), dtype=torch.float32)
    gt_labels = torch.zeros((batch_size, max_gt), dtype=torch.int64)
    for b, frame in enumerate(frames):
        m = len(frame.gt_boxes)
        if m:
            gt_boxes[b, :m] = torch.from_numpy(np.asarray(frame.gt_boxes, dtype=np.float32))
            gt_labels[b, :m] = torch.from_numpy(np.asarray(frame.gt_labels, dtype=np.int64))
    return Batch(
        batch_size=batch_size,
        voxel_features=torch.cat(feats).float(),
        voxel_coords=voxel_coords,
        voxel_num_points=torch.cat(nums),
        voxel_centers=voxel_centers(voxel_coords, cfg.voxel_size, cfg.point_cloud_range),
        gt_boxes=gt_boxes,
        gt_labels=gt_labels,
        spatial_shape=cfg.spatial_shape,
        voxel_size=tuple(float(v) for v in cfg.voxel_size),
        point_cloud_range=tuple(float(v) for v in cfg.point_cloud_range),
        frame_ids=[f.frame_id for f in frames],
        calibs=[f.calib for f in frames],
        image_sizes=[tuple(f.image_size) for f in frames],
        frames=list(frames) if keep_frames else [],
    )
