"""The whole detector as one graph-capturable module.

``DetectorGraph(model, data_cfg)(points)`` is the test path of
:class:`~parta2.engine.inference.Detector` (range crop, voxelisation, the model in eval
mode, its detections) written so that ``torch.export`` can capture it with a dynamic
number of points N and of detections K: one frame, no Python object in or out.

Frames: points and boxes in the LiDAR frame. The camera field-of-view crop needs a
calibration and is not in the graph (:class:`~parta2.export.runtime.ExportedDetector`
applies it before the graph, as ``Detector`` does).

Run under ``parta2.sparse.use_backend("gather")`` (what :func:`export_detector` does) so
that the sparse convolutions are the graph-friendly engine; the data-dependent steps that
change form while exporting (NMS, voxel cap, RoI pooling bookkeeping) branch on
``parta2.capture.capturing()`` and compute the same results as the eager path.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from parta2.data.config import DataConfig
from parta2.ops.voxelize import voxel_centers, voxelize
from parta2.structures import Batch

__all__ = ["DetectorGraph", "AffineNorm", "freeze_batchnorm1d"]


class AffineNorm(nn.Module):
    """An eval-mode ``BatchNorm1d`` as ``x * scale + shift`` (C,) each: the same function,
    without batch norm's empty-input branch (which ``torch.export`` cannot decide for a
    data-dependent number of rows)."""

    def __init__(self, bn: nn.BatchNorm1d):
        super().__init__()
        inv = torch.rsqrt(bn.running_var.double() + bn.eps)
        w = bn.weight.double() if bn.weight is not None else torch.ones_like(inv)
        b = bn.bias.double() if bn.bias is not None else torch.zeros_like(inv)
        scale = w * inv
        self.register_buffer("scale", scale.to(bn.running_var.dtype))
        self.register_buffer("shift", (b - bn.running_mean.double() * scale).to(bn.running_var.dtype))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale + self.shift


def freeze_batchnorm1d(module: nn.Module) -> nn.Module:
    """Replace every ``BatchNorm1d`` of ``module`` (in place) by its :class:`AffineNorm`."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm1d) and child.track_running_stats:
            setattr(module, name, AffineNorm(child))
        else:
            freeze_batchnorm1d(child)
    return module


class DetectorGraph(nn.Module):
    """``forward(points (N, C>=4) float32) -> (boxes (K, 7), scores (K,), labels (K,) int64)``.

    Columns of ``points``: x, y, z, intensity (LiDAR frame); rows with a NaN/inf coordinate
    fall outside the grid and are dropped. Detections by descending score, labels 1..K
    (``class_names[k - 1]``).
    """

    def __init__(self, model: nn.Module, data_cfg: DataConfig):
        super().__init__()
        self.model = freeze_batchnorm1d(copy.deepcopy(model)).eval()
        self.class_names = list(model.class_names)
        self.voxel_size = tuple(float(v) for v in data_cfg.voxel_size)
        self.point_cloud_range = tuple(float(v) for v in data_cfg.point_cloud_range)
        self.max_points_per_voxel = int(data_cfg.max_points_per_voxel)
        self.max_voxels = int(data_cfg.max_voxels_test)
        self.spatial_shape = tuple(int(v) for v in data_cfg.spatial_shape)

    def batch(self, points: Tensor) -> Batch:
        """The one-frame test :class:`Batch` of ``points`` (the range crop, then voxels)."""
        pts = points[:, :4].float()
        r = torch.tensor(self.point_cloud_range, dtype=torch.float64, device=pts.device)
        xyz = pts[:, :3].double()
        inside = ((xyz >= r[:3]) & (xyz < r[3:])).all(dim=1)  # the range crop's rule
        pts = pts[inside]
        vox = voxelize(pts, self.voxel_size, self.point_cloud_range, self.max_points_per_voxel,
                       self.max_voxels)
        coords = torch.cat([torch.zeros_like(vox.coords[:, :1]), vox.coords], dim=1)  # (V, 4)
        return Batch(
            batch_size=1,
            voxel_features=vox.features.float(),
            voxel_coords=coords,
            voxel_num_points=vox.num_points,
            voxel_centers=voxel_centers(coords, self.voxel_size, self.point_cloud_range),
            gt_boxes=pts.new_zeros(1, 1, 7),
            gt_labels=torch.zeros(1, 1, dtype=torch.int64, device=pts.device),
            spatial_shape=self.spatial_shape,
            voxel_size=self.voxel_size,
            point_cloud_range=self.point_cloud_range,
            frame_ids=[""],
        )

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        det = self.model(self.batch(points))[0]
        return det.boxes, det.scores, det.labels
