"""Stage-II proposal target sampling: which RoIs train stage II, and their targets.

Paper §3.4 ("Training and inference details"): 128 proposals per frame, 1:1
positives and negatives, positive = 3D IoU >= 0.55 with its ground truth.
The paper does not say how negatives are drawn; this follows OpenPCDet's
``ProposalTargetLayer`` (``PartA2.yaml``: ``SAMPLE_ROI_BY_EACH_CLASS``,
``CLS_BG_THRESH_LO 0.1``, ``HARD_BG_RATIO 0.8``). All functions are pure
tensor in / tensor out, without gradient; the randomness comes from
``generator`` (None: torch's global RNG).

Shape shorthand: R RoIs of one frame, M GT boxes of one frame, S sampled
RoIs (``roi_per_image`` per frame), B batch.

Rules (:func:`sample_rois`):

1. **Matching** (:func:`match_rois`): each RoI's best 3D IoU over the GT
   boxes of the frame — only those of the RoI's own class when
   ``sample_by_class`` (OpenPCDet ``SAMPLE_ROI_BY_EACH_CLASS``).
2. **Foreground**: ``max_iou >= fg_iou`` (0.55). At most
   ``round(fg_fraction * roi_per_image)`` (64) are drawn, without replacement.
3. **Background**: ``max_iou < fg_iou``, split into *hard* ``[bg_iou_lo,
   fg_iou)`` and *easy* ``[0, bg_iou_lo)`` (``bg_iou_lo`` 0.1). The background
   quota ``roi_per_image - num_fg_drawn`` takes ``min(hard_bg_ratio * quota,
   num_hard)`` hard ones and fills up with easy ones, both drawn *with
   replacement*; with one pool empty the other supplies all.
4. With no background at all, the whole quota is foreground, drawn with
   replacement. So every frame with at least one RoI gives exactly
   ``roi_per_image`` samples (repeats possible, as in OpenPCDet); a frame with
   no RoI gives none.

**GT boxes as RoIs.** OpenPCDet's Part-A² does not add the GT boxes to the
RoI set (detectron2 does, ``proposal_append_gt``); ``add_gt_rois`` (default
False) appends each frame's GT boxes (score 1) to its proposals before
matching — useful when stage I is still untrained and gives no positive.
``jittered_gt_rois`` (default 0) appends that many perturbed copies of each GT
box instead (:func:`jitter_boxes`): positives of every IoU, so that the
refinement and the IoU-guided score learn from the first step on.

Targets: the matched GT box of each sampled RoI (the RoI itself where there
is none, so that encoding stays finite), its IoU, ``fg`` (= the box
refinement mask, IoU >= ``fg_iou``) and the score label (:func:`score_targets`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from parta2.geometry import iou_3d
from parta2.model.config import RoIHeadConfig
from parta2.structures import Proposals

__all__ = [
    "RoITargets",
    "match_rois",
    "sample_rois",
    "iou_soft_labels",
    "score_targets",
    "sample_rois_for_batch",
    "jitter_boxes",
]


@dataclass
class RoITargets:
    """The sampled RoIs of a batch and their stage-II targets (no grad), sorted by frame.

    Attributes:
        rois: (S, 7) LiDAR boxes.
        roi_labels: (S,) int64 classes 1..K.
        roi_scores: (S,) stage-I scores.
        batch_idx: (S,) int64 frame of each RoI (non-decreasing).
        gt_boxes: (S, 7) matched GT box (the RoI itself where no GT matched).
        iou: (S,) 3D IoU with the matched GT (0 where none).
        fg: (S,) bool, IoU >= fg_iou: the RoIs whose box is refined.
        score_labels: (S,) float targets of the score branch.
    """

    rois: Tensor
    roi_labels: Tensor
    roi_scores: Tensor
    batch_idx: Tensor
    gt_boxes: Tensor
    iou: Tensor
    fg: Tensor
    score_labels: Tensor

    def __len__(self) -> int:
        return int(self.rois.shape[0])

    @property
    def num_fg(self) -> Tensor:
        """T_pos of the paper's L_refine / T_pos (a 0-d int64 tensor)."""
        return self.fg.sum()


@torch.no_grad()
def match_rois(rois: Tensor, roi_labels: Tensor, gt_boxes: Tensor, gt_labels: Tensor,
               by_class: bool = True) -> tuple[Tensor, Tensor]:
    """Best 3D IoU of every RoI of one frame over its GT boxes.

    Args:
        rois: (R, 7); roi_labels: (R,) int64 1..K.
        gt_boxes: (M, 7) real boxes (no padding); gt_labels: (M,) int64 1..K.
        by_class: compare a RoI only with the GT boxes of its class.
    Returns:
        ``max_iou`` (R,) in rois' dtype (0 where no candidate GT) and
        ``gt_index`` (R,) int64 into ``gt_boxes`` (-1 where no candidate GT).
    """
    r, m = rois.shape[0], gt_boxes.shape[0]
    max_iou = rois.new_zeros(r)
    gt_index = torch.full((r,), -1, dtype=torch.int64, device=rois.device)
    if r == 0 or m == 0:
        return max_iou, gt_index
    iou = iou_3d(rois, gt_boxes.to(rois.dtype))  # (R, M)
    if by_class:
        iou = torch.where(roi_labels.view(-1, 1) == gt_labels.view(1, -1), iou, iou.new_tensor(-1.0))
    best, idx = iou.max(dim=1)
    has = best >= 0  # False only when by_class and no GT of the RoI's class
    max_iou = torch.where(has, best, max_iou)
    gt_index = torch.where(has, idx, gt_index)
    return max_iou, gt_index


def _draw(pool: Tensor, count: int, replace: bool, generator: torch.Generator | None) -> Tensor:
    """``count`` entries of ``pool`` (1-D), uniformly, with or without replacement."""
    if count <= 0 or pool.numel() == 0:
        return pool[:0]
    if replace:
        pick = torch.randint(pool.numel(), (count,), generator=generator, device=pool.device)
    else:
        pick = torch.randperm(pool.numel(), generator=generator, device=pool.device)[:count]
    return pool[pick]


@torch.no_grad()
def sample_rois(max_iou: Tensor, roi_per_image: int = 128, fg_fraction: float = 0.5,
                fg_iou: float = 0.55, bg_iou_lo: float = 0.1, hard_bg_ratio: float = 0.8,
                generator: torch.Generator | None = None) -> Tensor:
    """Indices of the RoIs of one frame that train stage II (rules 2-4 of the module docstring).

    Args:
        max_iou: (R,) best IoU of each RoI (:func:`match_rois`).
    Returns:
        (S,) int64 indices into the RoIs, foregrounds first; S = ``roi_per_image``
        if R > 0, else 0.
    """
    device = max_iou.device
    if max_iou.numel() == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    fg_pool = torch.nonzero(max_iou >= fg_iou).squeeze(1)
    hard_pool = torch.nonzero((max_iou < fg_iou) & (max_iou >= bg_iou_lo)).squeeze(1)
    easy_pool = torch.nonzero(max_iou < bg_iou_lo).squeeze(1)
    num_bg = hard_pool.numel() + easy_pool.numel()
    if num_bg == 0:  # foreground only: fill the whole sample with repeats
        return _draw(fg_pool, roi_per_image, True, generator)
    fg_quota = min(int(round(fg_fraction * roi_per_image)), fg_pool.numel())
    fg = _draw(fg_pool, fg_quota, False, generator)
    bg_quota = roi_per_image - fg_quota
    if hard_pool.numel() and easy_pool.numel():
        num_hard = min(int(bg_quota * hard_bg_ratio), hard_pool.numel())
    else:
        num_hard = bg_quota if hard_pool.numel() else 0
    hard = _draw(hard_pool, num_hard, True, generator)
    easy = _draw(easy_pool, bg_quota - num_hard, True, generator)
    return torch.cat([fg, hard, easy])


def iou_soft_labels(iou: Tensor, lo: float = 0.25, hi: float = 0.75) -> Tensor:
    """Paper eq. iou_cls: 0 below ``lo``, 1 above ``hi``, linear between.

    ``(iou - lo) / (hi - lo)`` clamped to [0, 1]; with (0.25, 0.75) that is ``2 IoU - 0.5``.
    """
    return ((iou - lo) / (hi - lo)).clamp(0.0, 1.0)


def score_targets(iou: Tensor, cfg: RoIHeadConfig) -> Tensor:
    """Score-branch targets: eq. iou_cls soft labels (``score_type: iou``) or, for the
    classification ablation (``cls``, paper Table 8, tab:nms_score), 1 for foreground (IoU >= fg_iou)
    and 0 otherwise (the paper's single positive/negative definition)."""
    if cfg.score_type == "iou":
        return iou_soft_labels(iou, cfg.score_iou_lo, cfg.score_iou_hi)
    return (iou >= cfg.fg_iou).to(iou.dtype)


@torch.no_grad()
def jitter_boxes(boxes: Tensor, sigmas: tuple[float, float, float], copies: int,
                 generator: torch.Generator | None = None) -> Tensor:
    """``copies`` perturbed versions of each box, (copies * M, 7), copy-major.

    Centre moved by N(0, (sigma_c * size)^2) per axis (in the LiDAR frame), each size
    scaled by exp(N(0, sigma_s^2)), heading turned by N(0, sigma_h^2).
    """
    sc, ss, sh = (float(v) for v in sigmas)
    b = boxes.repeat(copies, 1)
    noise = torch.randn(b.shape[0], 7, generator=generator, dtype=b.dtype).to(b.device)
    return torch.cat([b[:, 0:3] + noise[:, 0:3] * sc * b[:, 3:6],
                      b[:, 3:6] * torch.exp(noise[:, 3:6] * ss),
                      b[:, 6:7] + noise[:, 6:7] * sh], dim=1)


def sample_rois_for_batch(proposals: Proposals, gt_boxes: Tensor, gt_labels: Tensor,
                          cfg: RoIHeadConfig, generator: torch.Generator | None = None
                          ) -> RoITargets:
    """Match, sample and label the RoIs of every frame (training).

    Args:
        proposals: (B, R) padded stage-I proposals (``roi_labels`` 0 = padding).
        gt_boxes: (B, M, 7) zero-padded GT; gt_labels: (B, M) int64, 0 = padding.
        cfg: ``roi_per_image``, ``fg_fraction``, ``fg_iou``, ``bg_iou_lo``,
            ``hard_bg_ratio``, ``sample_by_class``, ``add_gt_rois``, ``jittered_gt_rois``,
            score settings.
    Returns:
        :class:`RoITargets` of ``S = sum_b S_b`` RoIs, frames in order.
    """
    per_frame = []
    for b in range(proposals.rois.shape[0]):
        valid = proposals.valid[b]
        rois, labels = proposals.rois[b][valid], proposals.roi_labels[b][valid]
        scores = proposals.roi_scores[b][valid]
        gt_valid = gt_labels[b] > 0
        gt, gt_lab = gt_boxes[b][gt_valid].to(rois.dtype), gt_labels[b][gt_valid]
        if cfg.add_gt_rois and gt.shape[0]:
            rois = torch.cat([rois, gt])
            labels = torch.cat([labels, gt_lab])
            scores = torch.cat([scores, scores.new_ones(gt.shape[0])])
        if cfg.jittered_gt_rois and gt.shape[0]:
            k = int(cfg.jittered_gt_rois)
            rois = torch.cat([rois, jitter_boxes(gt, cfg.gt_roi_jitter, k, generator)])
            labels = torch.cat([labels, gt_lab.repeat(k)])
            scores = torch.cat([scores, scores.new_ones(gt.shape[0] * k)])
        max_iou, gt_index = match_rois(rois, labels, gt, gt_lab, cfg.sample_by_class)
        keep = sample_rois(max_iou, cfg.roi_per_image, cfg.fg_fraction, cfg.fg_iou,
                           cfg.bg_iou_lo, cfg.hard_bg_ratio, generator)
        rois_s, idx_s, iou_s = rois[keep], gt_index[keep], max_iou[keep]
        matched = torch.where((idx_s >= 0).unsqueeze(1), gt[idx_s.clamp(min=0)] if gt.shape[0]
                              else rois_s, rois_s)
        per_frame.append((rois_s, labels[keep], scores[keep],
                          torch.full_like(keep, b), matched, iou_s))
    cols = [torch.cat(c) for c in zip(*per_frame)] if per_frame else None
    if cols is None:  # B = 0
        z = proposals.rois.new_zeros(0, 7)
        i = torch.zeros(0, dtype=torch.int64, device=z.device)
        cols = [z, i, z[:, 0], i, z, z[:, 0]]
    rois, labels, scores, batch_idx, matched, iou = cols
    return RoITargets(rois=rois, roi_labels=labels, roi_scores=scores, batch_idx=batch_idx,
                      gt_boxes=matched, iou=iou, fg=iou >= cfg.fg_iou,
                      score_labels=score_targets(iou, cfg))
