"""Stage-II losses (paper §3.4, ``L_aggregation = L_score + L_box_refine / T_pos``).

Shape shorthand: S sampled RoIs of the batch, T_pos of them foreground.

* ``L_score``: binary cross-entropy of the score logit against the score label
  (paper eq. iou_cls soft IoU label, or 0/1 for the classification ablation), averaged
  over the S sampled RoIs (OpenPCDet ``BinaryCrossEntropy`` over the valid RoIs).
* ``L_box``: smooth-L1 (beta ``roi_head.smooth_l1_beta``, OpenPCDet 1/9) of the
  seven residuals (:func:`parta2.model.roi_coder.encode_refinement`), times
  ``roi_head.code_weights``, summed over the foreground RoIs, divided by T_pos.
* ``L_corner`` (F-PointNet's corner regularisation, OpenPCDet
  ``get_corner_loss_lidar``): per foreground RoI, the mean over the 8 corners of
  smooth-L1 (beta ``roi_head.corner_loss_beta`` = 1 m) of the distance between the
  predicted and the GT corner, the GT taken as is or turned by pi, whichever is
  nearer (so the flipped heading target costs nothing); summed, divided by T_pos.
  Computed in the RoI's canonical frame (distances are frame-independent).

A batch without foreground gives exact zeros for ``L_box`` / ``L_corner`` that
still back-propagate (zero gradients).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from parta2.geometry import box_frame_to_points
from parta2.model.config import RoIHeadConfig
from parta2.model.losses import smooth_l1, weighted_sum
from parta2.model.roi_coder import boxes_to_canonical, decode_canonical, encode_refinement
from parta2.model.roi_sampler import RoITargets

__all__ = ["box_corners", "corner_loss", "roi_losses"]

# Unit corners (times (dx, dy, dz) / 2); the order of parta2.geometry.boxes_to_corners.
_CORNERS = ((1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1),
            (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, 1))  # fmt: skip


def box_corners(boxes: Tensor) -> Tensor:
    """(N, 7) -> (N, 8, 3) corners, differentiable and unchecked (predictions may be wild)."""
    tmpl = boxes.new_tensor(_CORNERS) * 0.5  # (8, 3)
    local = boxes[:, None, 3:6] * tmpl  # (N, 8, 3)
    return box_frame_to_points(local, boxes[:, None])  # (N, 8, 3)


def corner_loss(pred: Tensor, gt: Tensor, beta: float = 1.0) -> Tensor:
    """Per-box corner loss (N,) of predicted (N, 7) vs GT (N, 7) boxes (module docstring)."""
    flipped = torch.cat([gt[:, :6], gt[:, 6:7] + math.pi], dim=1)
    pc = box_corners(pred)
    dist = torch.minimum((pc - box_corners(gt)).norm(dim=2),
                         (pc - box_corners(flipped)).norm(dim=2))  # (N, 8)
    return smooth_l1(dist, torch.zeros_like(dist), beta).mean(dim=1)


def roi_losses(score_logits: Tensor, box_deltas: Tensor, targets: RoITargets,
               cfg: RoIHeadConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Unweighted ``(L_score, L_box / T_pos, L_corner / T_pos)`` of one batch.

    Args:
        score_logits: (S,) raw score-branch outputs; box_deltas: (S, 7) residuals.
        targets: the sampled RoIs and their targets (S rows, same order).
    """
    fg = targets.fg
    num_fg = targets.num_fg
    # targets from absolute LiDAR coordinates: never in half precision (at 70 m a float16
    # centre is off by up to 3 cm), whatever dtype autocast gave the head's outputs
    dtype = torch.promote_types(box_deltas.dtype, torch.float32)
    box_deltas, score_logits = box_deltas.to(dtype), score_logits.to(dtype)
    l_score = F.binary_cross_entropy_with_logits(
        score_logits, targets.score_labels.to(score_logits.dtype), reduction="mean"
    ) if score_logits.numel() else score_logits.sum()

    rois = targets.rois.to(dtype)
    gt = targets.gt_boxes.to(dtype)
    with torch.no_grad():
        reg_t = torch.zeros_like(box_deltas)
        if bool(fg.any()):
            reg_t[fg] = encode_refinement(gt[fg], rois[fg])
    weights = box_deltas.new_tensor(cfg.code_weights)
    box = (smooth_l1(box_deltas, reg_t, cfg.smooth_l1_beta) * weights).sum(dim=1)  # (S,)
    fg_w = fg.to(box_deltas.dtype)
    l_box = weighted_sum(box, fg_w, num_fg)

    # foreground rows only: exp() of a background row's size residual may overflow
    pred_c = decode_canonical(box_deltas[fg], rois[fg])  # (T_pos, 7) canonical frame
    gt_c = boxes_to_canonical(gt[fg], rois[fg])
    corner = corner_loss(pred_c, gt_c, cfg.corner_loss_beta)  # (T_pos,)
    l_corner = weighted_sum(corner, torch.ones_like(corner), num_fg)
    return l_score, l_box, l_corner
