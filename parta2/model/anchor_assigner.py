"""Anchor-to-GT matching of Part-A²-anchor (paper §3.1.3; OpenPCDet ``AxisAlignedTargetAssigner``).

Shape shorthand: B batch, N anchors, M GT boxes of a frame (padded), G the GT
boxes of one class of one frame, Nk the anchors of that class.

Rule, per frame and per class (anchors of class k only see GT of class k):

* IoU = BEV IoU of anchors and GT boxes: ``"axis_aligned"`` snaps both to the
  nearest axis first and takes the axis-aligned IoU (OpenPCDet's
  ``boxes3d_nearest_bev_iou``; cheap, and exact for the 0/90° anchors
  against axis-near GT), ``"rotated"`` is the exact rotated BEV IoU.
* anchor max IoU >= matched threshold -> positive, matched to its argmax GT;
* anchor max IoU < unmatched threshold -> negative (background);
* otherwise ignored (-1);
* ``force_match_best``: every GT's best anchors (all anchors reaching that
  GT's max IoU, if > 0) are positive, matched to their own argmax GT.

The core :func:`match_anchors` is pure: an IoU matrix in, assignments out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from parta2.geometry import iou_bev, iou_bev_axis_aligned

__all__ = ["IGNORE", "BACKGROUND", "match_anchors", "AnchorTargets", "assign_anchor_targets"]

#: assignment codes of :func:`match_anchors` (a GT index is >= 0).
BACKGROUND = -1
IGNORE = -2


def match_anchors(iou: Tensor, matched_threshold: float, unmatched_threshold: float,
                  force_match_best: bool = True) -> Tensor:
    """Match anchors to GT boxes from their IoU matrix.

    Args:
        iou: (Nk, G) IoU of every anchor with every GT box (G may be 0).
    Returns:
        (Nk,) int64: the matched GT index (>= 0), ``BACKGROUND`` (-1) or ``IGNORE`` (-2).
    """
    n, g = iou.shape
    out = torch.full((n,), IGNORE, dtype=torch.int64, device=iou.device)
    if g == 0 or n == 0:
        out.fill_(BACKGROUND)
        return out
    best_iou, best_gt = iou.max(dim=1)  # (Nk,)
    out[best_iou < unmatched_threshold] = BACKGROUND
    pos = best_iou >= matched_threshold
    out[pos] = best_gt[pos]
    if force_match_best:
        gt_best = iou.max(dim=0).values  # (G,)
        gt_best = torch.where(gt_best > 0, gt_best, torch.full_like(gt_best, -1.0))
        forced = (iou == gt_best[None, :]).any(dim=1)  # (Nk,)
        out[forced] = best_gt[forced]
    return out


@dataclass
class AnchorTargets:
    """Training targets of every anchor of a batch (made without gradient).

    Attributes:
        labels: (B, N) int64: -1 ignored, 0 background, 1..K positive of that class.
        gt_boxes: (B, N, 7) the matched GT box of each positive (zeros elsewhere).
    """

    labels: Tensor
    gt_boxes: Tensor

    @property
    def positive(self) -> Tensor:
        return self.labels > 0

    @property
    def cared(self) -> Tensor:
        """(B, N) bool: positives and negatives (not ignored)."""
        return self.labels >= 0


def _bev_iou(anchors: Tensor, gt: Tensor, iou_type: str) -> Tensor:
    if iou_type == "axis_aligned":
        return iou_bev_axis_aligned(anchors, gt)
    if iou_type == "rotated":
        return iou_bev(anchors, gt)
    raise ValueError(f"iou_type must be 'axis_aligned' or 'rotated', got {iou_type!r}")


@torch.no_grad()
def assign_anchor_targets(anchors: Tensor, anchor_labels: Tensor, gt_boxes: Tensor, gt_labels: Tensor,
                          thresholds: list[tuple[float, float]], iou_type: str = "axis_aligned",
                          force_match_best: bool = True) -> AnchorTargets:
    """Per-anchor labels and matched GT boxes for a batch.

    Args:
        anchors: (N, 7) anchor boxes (shared by the frames).
        anchor_labels: (N,) int64 class 1..K of each anchor.
        gt_boxes: (B, M, 7) zero-padded; gt_labels: (B, M) int64, 0 = padding.
        thresholds: per class k (index k-1), (matched, unmatched) BEV IoU.
    """
    b = gt_boxes.shape[0]
    n = anchors.shape[0]
    labels = torch.zeros(b, n, dtype=torch.int64, device=anchors.device)
    matched = anchors.new_zeros(b, n, 7)
    class_rows = [torch.nonzero(anchor_labels == k).squeeze(1) for k in range(1, len(thresholds) + 1)]
    for i in range(b):
        for k, rows in enumerate(class_rows, start=1):
            gt_mask = gt_labels[i] == k
            if rows.numel() == 0:
                continue
            gt = gt_boxes[i][gt_mask].to(anchors.dtype)
            if gt.shape[0] == 0:
                continue  # all background (labels already 0)
            hi, lo = thresholds[k - 1]
            assign = match_anchors(_bev_iou(anchors[rows], gt, iou_type), hi, lo, force_match_best)
            lab = torch.zeros_like(assign)
            lab[assign == IGNORE] = -1
            pos = assign >= 0
            lab[pos] = k
            labels[i, rows] = lab
            matched[i, rows[pos]] = gt[assign[pos]]
    return AnchorTargets(labels=labels, gt_boxes=matched)
