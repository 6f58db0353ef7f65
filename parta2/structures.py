"""The typed data that flows between parta2's stages.

``data`` makes :class:`Frame` s -> ``data.pipeline.collate`` makes a
:class:`Batch` -> the model's stage I makes :class:`PointOutputs` and
:class:`Proposals` -> stage II makes :class:`Detections` (one per frame) in
evaluation, or a :class:`Losses` in training.

The box convention (one place states it; every module refers here)::

            +y (left)
             ^
             |      dx (length, along the heading)
             |   +-----------+
             |   |     c ----+---> heading (yaw), counter-clockwise from +x
             |   +-----------+
             |        dy (width)
             +---------------------> +x (forward)

A LiDAR box is ``(x, y, z, dx, dy, dz, heading)`` in metres / radians:
(x, y, z) is the geometric centre, dz the height along +z, heading the yaw
about +z counter-clockwise from +x. KITTI camera labels (bottom centre,
``h w l``, ``rotation_y``) are converted once, at the file boundary.

Shape shorthand: B batch, N points, M ground-truth boxes, V voxels,
P stage-I points (voxel centres), R RoIs per frame, K detections, C channels.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["Frame", "Batch", "PointOutputs", "Proposals", "Detections", "Losses"]


@dataclass
class Frame:
    """One LiDAR frame with its annotations, in numpy, LiDAR frame.

    Attributes:
        frame_id: KITTI id, e.g. ``"000042"``.
        points: (N, 4) float32 ``x, y, z, intensity``.
        gt_boxes: (M, 7) float32 LiDAR boxes of the *target* classes only.
        gt_names: (M,) str class names of ``gt_boxes``.
        gt_labels: (M,) int64 class labels 1..K (index into the config's
            class list + 1), aligned with ``gt_boxes``.
        difficulty: (M,) int64 KITTI difficulty 0 easy, 1 moderate, 2 hard,
            -1 none of them.
        occlusion: (M,) int64 KITTI occlusion level 0..3.
        truncation: (M,) float32 KITTI truncation 0..1.
        num_points_in_gt: (M,) int64 points inside each box (-1 if unknown).
        calib: the frame's ``Calibration`` (``parta2.data.kitti``) or None (the
            camera-free layout).
        image_size: (height, width) of image_2 in pixels.
        annos: the frame's full KITTI label objects (camera frame, every
            class incl. DontCare) for evaluation; for the camera-free layout a
            ``parta2.data.custom.LidarLabels`` (LiDAR boxes of every labelled class,
            their point counts); or None.
    """

    frame_id: str
    points: np.ndarray
    gt_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))
    gt_names: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype="<U16"))
    gt_labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    difficulty: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    occlusion: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    truncation: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    num_points_in_gt: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    calib: Any = None
    image_size: tuple[int, int] = (375, 1242)
    annos: Any = None

    def select_boxes(self, keep: np.ndarray) -> Frame:
        """A copy keeping only the ground-truth boxes where ``keep`` (bool (M,) or indices)."""
        return dataclasses.replace(
            self,
            gt_boxes=self.gt_boxes[keep],
            gt_names=self.gt_names[keep],
            gt_labels=self.gt_labels[keep],
            difficulty=self.difficulty[keep],
            occlusion=self.occlusion[keep],
            truncation=self.truncation[keep],
            num_points_in_gt=self.num_points_in_gt[keep],
        )


def _to(x, device):
    return x.to(device) if isinstance(x, Tensor) else x


@dataclass
class Batch:
    """A collated mini-batch, in torch, ready for the model.

    Attributes:
        batch_size: B.
        voxel_features: (V, 4) float32 mean ``x, y, z, intensity`` of the
            points of each voxel.
        voxel_coords: (V, 4) int64 ``(b, z, y, x)`` grid indices.
        voxel_num_points: (V,) int64 points averaged into each voxel.
        voxel_centers: (V, 3) float32 LiDAR coordinates of voxel centres
            (the "points" of stage I), aligned with ``voxel_coords``.
        gt_boxes: (B, Mmax, 7) float32 LiDAR boxes, zero-padded.
        gt_labels: (B, Mmax) int64 labels 1..K, 0 = padding.
        spatial_shape: (D, H, W) = (nz, ny, nx) of the voxel grid.
        voxel_size: (3,) ``(vx, vy, vz)`` metres.
        point_cloud_range: (6,) ``(x0, y0, z0, x1, y1, z1)`` metres.
        frame_ids: B KITTI ids.
        calibs: B calibrations (or None).
        image_sizes: B ``(height, width)``.
        frames: the source frames (kept for evaluation; may be empty).
    """

    batch_size: int
    voxel_features: Tensor
    voxel_coords: Tensor
    voxel_num_points: Tensor
    voxel_centers: Tensor
    gt_boxes: Tensor
    gt_labels: Tensor
    spatial_shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float]
    point_cloud_range: tuple[float, float, float, float, float, float]
    frame_ids: list[str] = field(default_factory=list)
    calibs: list[Any] = field(default_factory=list)
    image_sizes: list[tuple[int, int]] = field(default_factory=list)
    frames: list[Frame] = field(default_factory=list)

    def to(self, device: torch.device | str) -> Batch:
        """A copy with every tensor on ``device``."""
        return dataclasses.replace(
            self, **{f.name: _to(getattr(self, f.name), device) for f in dataclasses.fields(self)}
        )

    @property
    def device(self) -> torch.device:
        return self.voxel_features.device


@dataclass
class PointOutputs:
    """Stage-I per-point predictions on the voxel-centre points.

    Attributes:
        batch_idx: (P,) int64 frame index of each point.
        coords: (P, 3) LiDAR xyz of each point (voxel centre).
        features: (P, C) decoder features.
        seg_logits: (P, S) segmentation logits (S = 1 for binary foreground,
            K for the multi-class head of Part-A²-free).
        part_logits: (P, 3) intra-object part-location logits.
        seg_scores: (P,) foreground probability (max over classes), no grad.
        part_locs: (P, 3) sigmoid part locations in [0, 1]^3, no grad.
    """

    batch_idx: Tensor
    coords: Tensor
    features: Tensor
    seg_logits: Tensor
    part_logits: Tensor
    seg_scores: Tensor
    part_locs: Tensor


@dataclass
class Proposals:
    """Stage-I proposals, padded per frame (produced without gradient).

    Attributes:
        rois: (B, R, 7) LiDAR boxes; padded slots are zero.
        roi_scores: (B, R) stage-I scores (after sigmoid).
        roi_labels: (B, R) int64 class labels 1..K; 0 marks a padded slot.
    """

    rois: Tensor
    roi_scores: Tensor
    roi_labels: Tensor

    @property
    def valid(self) -> Tensor:
        """(B, R) bool, True for real proposals."""
        return self.roi_labels > 0


@dataclass
class Detections:
    """Final detections of one frame (LiDAR frame).

    Attributes:
        boxes: (K, 7) LiDAR boxes.
        scores: (K,) confidence.
        labels: (K,) int64 labels 1..K.
        names: class names, indexed by ``label - 1``.
        frame_id: KITTI id or "" for raw input.
        point_coords / point_seg_scores / point_part_locs: optional stage-I
            per-point outputs of this frame: (P, 3), (P,), (P, 3).
        proposals / proposal_scores: optional (R, 7) / (R,) stage-I RoIs
            (for proposal-recall evaluation).
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    names: list[str]
    frame_id: str = ""
    point_coords: Tensor | None = None
    point_seg_scores: Tensor | None = None
    point_part_locs: Tensor | None = None
    proposals: Tensor | None = None
    proposal_scores: Tensor | None = None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def label_names(self) -> list[str]:
        """The class name of every detection."""
        return [self.names[int(i) - 1] for i in self.labels.tolist()]

    def to(self, device: torch.device | str) -> Detections:
        return dataclasses.replace(
            self, **{f.name: _to(getattr(self, f.name), device) for f in dataclasses.fields(self)}
        )


@dataclass
class Losses:
    """The training losses of one forward pass (paper Eq. L_total).

    Every term is a scalar tensor, already normalised and weighted; terms a
    model variant does not use stay ``None``. ``total`` is their sum.
    """

    seg: Tensor | None = None
    part: Tensor | None = None
    rpn_cls: Tensor | None = None
    rpn_box: Tensor | None = None
    rpn_dir: Tensor | None = None
    point_box: Tensor | None = None
    roi_score: Tensor | None = None
    roi_box: Tensor | None = None
    roi_corner: Tensor | None = None

    def terms(self) -> dict[str, Tensor]:
        """The terms that are set, by name."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        }

    @property
    def total(self) -> Tensor:
        terms = list(self.terms().values())
        if not terms:
            raise ValueError("Losses has no terms")
        return torch.stack([t.reshape(()) for t in terms]).sum()

    def as_floats(self) -> dict[str, float]:
        """Every term and the total as Python floats (for logging)."""
        out = {k: float(v.detach()) for k, v in self.terms().items()}
        out["total"] = float(self.total.detach())
        return out
