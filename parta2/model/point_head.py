"""Stage-I point head: foreground segmentation + intra-object part locations (paper §3.1.2).

Shape shorthand: P stage-I points (voxel centres of the whole batch), C decoder
channels, K classes, B batch, M GT boxes per frame (padded).

Targets (DESIGN.md §4): a point inside a GT box is foreground (label of the
box); a point inside the box enlarged by ``gt_extra_width`` (0.2 m) but in no
box is ignored; every other point is background. The part-location target
of a foreground point is its location in its box (DESIGN.md §2), in [0, 1]^3.

Losses (paper ``L_aware``): ``L_seg`` is the focal loss summed over the
non-ignored points and divided by ``N_pos`` (the focal-loss paper's
normalisation; the paper writes ``L_seg`` bare); ``L_part`` is the BCE of the
sigmoid part locations summed over foreground points and their three
coordinates, divided by ``N_pos``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from parta2.geometry import enlarge_boxes, points_in_boxes
from parta2.geometry.coders import part_location_targets
from parta2.model.config import PointHeadConfig
from parta2.model.losses import sigmoid_focal_loss, weighted_sum
from parta2.structures import PointOutputs

__all__ = ["PointTargets", "PointHead", "assign_point_targets", "make_mlp", "FOCAL_PRIOR"]

#: initial foreground probability of classification outputs (focal-loss paper, pi = 0.01).
FOCAL_PRIOR = 0.01


def make_mlp(in_channels: int, hidden: tuple[int, ...], out_channels: int,
             prior: float | None = None) -> nn.Sequential:
    """Per-point MLP: (Linear no-bias + BN1d + ReLU) per hidden width, then Linear.

    ``prior`` sets the last bias to ``-log((1 - prior) / prior)`` (focal-loss init).
    """
    layers: list[nn.Module] = []
    c = in_channels
    for h in hidden:
        layers += [nn.Linear(c, h, bias=False), nn.BatchNorm1d(h), nn.ReLU()]
        c = h
    last = nn.Linear(c, out_channels)
    if prior is not None:
        nn.init.constant_(last.bias, -math.log((1.0 - prior) / prior))
    layers.append(last)
    return nn.Sequential(*layers)


@dataclass
class PointTargets:
    """Per-point training targets (made without gradient).

    Attributes:
        labels: (P,) int64: -1 ignored, 0 background, 1..K the class of the box.
        gt_boxes: (P, 7) the box of each foreground point (zeros elsewhere).
        part_targets: (P, 3) part locations in [0, 1]^3 (zeros off the foreground).
    """

    labels: Tensor
    gt_boxes: Tensor
    part_targets: Tensor

    @property
    def foreground(self) -> Tensor:
        """(P,) bool."""
        return self.labels > 0

    @property
    def num_foreground(self) -> Tensor:
        return self.foreground.sum()


@torch.no_grad()
def assign_point_targets(coords: Tensor, batch_idx: Tensor, gt_boxes: Tensor, gt_labels: Tensor,
                         extra_width: tuple[float, float, float],
                         part_frame: str = "box") -> PointTargets:
    """Segmentation / part targets of the stage-I points.

    Args:
        coords: (P, 3) LiDAR xyz of the points.
        batch_idx: (P,) int64 frame of each point.
        gt_boxes: (B, M, 7) zero-padded GT boxes.
        gt_labels: (B, M) int64 labels 1..K, 0 = padding.
        extra_width: (3,) metres added to (dx, dy, dz) for the ignore band.
        part_frame: ``"box"`` or ``"axis"`` (``PointHeadConfig.part_frame``).
    """
    p = coords.shape[0]
    labels = torch.zeros(p, dtype=torch.int64, device=coords.device)
    point_boxes = coords.new_zeros(p, 7)
    for b in range(gt_boxes.shape[0]):
        valid = gt_labels[b] > 0
        if not bool(valid.any()):
            continue
        rows = torch.nonzero(batch_idx == b).squeeze(1)
        if rows.numel() == 0:
            continue
        boxes = gt_boxes[b][valid].to(coords.dtype)
        box_labels = gt_labels[b][valid]
        pts = coords[rows]
        inside = points_in_boxes(pts, boxes)  # (Pb,) box index or -1
        in_band = points_in_boxes(pts, enlarge_boxes(boxes, coords.new_tensor(extra_width)))
        fg = inside >= 0
        lab = torch.zeros_like(inside)
        lab[fg] = box_labels[inside[fg]]
        lab[(~fg) & (in_band >= 0)] = -1
        labels[rows] = lab
        point_boxes[rows[fg]] = boxes[inside[fg]]
    fg = labels > 0
    parts = coords.new_zeros(p, 3)
    if bool(fg.any()):
        parts[fg] = part_location_targets(coords[fg], point_boxes[fg],
                                          frame=part_frame).clamp(0.0, 1.0)
    return PointTargets(labels=labels, gt_boxes=point_boxes, part_targets=parts)


class PointHead(nn.Module):
    """Segmentation and part-location branches on the decoder features.

    ``forward`` predicts, ``assign_targets`` labels (no grad), ``loss`` scores.
    """

    def __init__(self, in_channels: int, num_classes: int, cfg: PointHeadConfig,
                 use_part: bool = True):
        super().__init__()
        self.cfg = cfg
        self.num_seg = num_classes if cfg.multiclass_seg else 1
        self.use_part = use_part
        self.seg = make_mlp(in_channels, tuple(cfg.fc_channels), self.num_seg, prior=FOCAL_PRIOR)
        self.part = make_mlp(in_channels, tuple(cfg.fc_channels), 3) if use_part else None

    def forward(self, features: Tensor, coords: Tensor, batch_idx: Tensor) -> PointOutputs:
        """
        Args:
            features: (P, C) decoder features; coords (P, 3) LiDAR xyz; batch_idx (P,).
        Returns:
            PointOutputs; without part supervision ``part_logits`` / ``part_locs``
            are (P, 0) (stage II then pools canonical coordinates).
        """
        seg_logits = self.seg(features)  # (P, S)
        if self.part is not None:
            part_logits = self.part(features)  # (P, 3)
        else:
            part_logits = features.new_zeros(features.shape[0], 0)
        with torch.no_grad():
            seg_scores = torch.sigmoid(seg_logits.detach()).max(dim=1).values
            part_locs = torch.sigmoid(part_logits.detach())
        return PointOutputs(
            batch_idx=batch_idx, coords=coords, features=features, seg_logits=seg_logits,
            part_logits=part_logits, seg_scores=seg_scores, part_locs=part_locs,
        )

    def assign_targets(self, coords: Tensor, batch_idx: Tensor, gt_boxes: Tensor,
                       gt_labels: Tensor) -> PointTargets:
        return assign_point_targets(coords, batch_idx, gt_boxes, gt_labels, self.cfg.gt_extra_width,
                                    self.cfg.part_frame)

    def loss(self, out: PointOutputs, targets: PointTargets) -> tuple[Tensor, Tensor | None]:
        """(L_seg, L_part) as in the module docstring (unweighted); L_part None without parts."""
        labels = targets.labels
        cared = (labels >= 0).to(out.seg_logits.dtype)  # (P,)
        num_pos = targets.num_foreground
        if self.num_seg == 1:
            seg_t = (labels > 0).to(out.seg_logits.dtype).unsqueeze(1)  # (P, 1)
        else:
            seg_t = F.one_hot(labels.clamp(min=0), self.num_seg + 1)[:, 1:].to(out.seg_logits.dtype)
        seg = sigmoid_focal_loss(out.seg_logits, seg_t, self.cfg.focal_alpha, self.cfg.focal_gamma)
        l_seg = weighted_sum(seg, cared, num_pos)
        if self.part is None:
            return l_seg, None
        fg = targets.foreground.to(out.part_logits.dtype)
        bce = F.binary_cross_entropy_with_logits(out.part_logits, targets.part_targets, reduction="none")
        l_part = weighted_sum(bce, fg, num_pos)
        return l_seg, l_part
