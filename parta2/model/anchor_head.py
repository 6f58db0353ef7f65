"""Anchor-based proposal head of Part-A²-anchor (paper §3.1.3; OpenPCDet ``AnchorHeadSingle``).

Shape shorthand: B batch, C (= 512) RPN channels, (H8, W8) BEV map, A anchors
per BEV cell (classes x rotations), N = H8 * W8 * A anchors, K classes.

Three 1x1 convs on the RPN map: class scores (A * K, one sigmoid per class
per anchor), box residuals (A * 7, :class:`~parta2.geometry.coders.ResidualCoder`,
paper eq. eqn:reg_targets) and direction bins (A * 2). Losses (paper ``L_aware``, all
divided by ``M_pos``, the positive anchors of the batch):

* ``rpn_cls``: sigmoid focal loss over positives and negatives;
* ``rpn_box``: smooth-L1 of the residuals, heading through the sine
  difference, times lambda (``loss.rpn_box`` = 2);
* ``rpn_dir``: cross-entropy of the direction bin, times lambda * beta
  (``loss.rpn_box * loss.rpn_dir`` = 2 * 0.1), beta being the paper's weight
  of L_dir inside L_box.

Direction bins (OpenPCDet, offset pi/4): ``bin = floor(limit_period(heading -
offset, 0, 2 pi) / pi)``; decoding puts the sine-ambiguous heading into the
predicted half-turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from parta2.geometry.coders import ResidualCoder, add_sin_difference, direction_targets
from parta2.model.anchor_assigner import AnchorTargets, assign_anchor_targets
from parta2.model.anchors import AnchorCache, AnchorSet
from parta2.model.backbone import BEVEncoder, RPNBackbone2D, UNetOutput
from parta2.model.config import AnchorClassConfig, AnchorHeadConfig, LossWeights
from parta2.model.losses import sigmoid_focal_loss, smooth_l1, weighted_sum
from parta2.model.point_head import FOCAL_PRIOR, PointTargets
from parta2.model.proposal_head import Candidates, ProposalHead
from parta2.model.proposal_layer import ProposalLayer
from parta2.structures import Batch, Losses, PointOutputs, Proposals

__all__ = ["AnchorPreds", "AnchorHead", "AnchorRPNPreds", "AnchorProposalHead",
           "anchor_classes_for", "NUM_DIR_BINS"]

#: direction classifier bins (SECOND / OpenPCDet: 2, i.e. which half-turn).
NUM_DIR_BINS = 2
#: std of the box conv init (OpenPCDet ``init_weights``).
BOX_INIT_STD = 0.001


@dataclass
class AnchorPreds:
    """Raw per-anchor outputs, flattened like the anchors.

    Attributes:
        cls_logits: (B, N, K); box_deltas: (B, N, 7); dir_logits: (B, N, 2) or None.
    """

    cls_logits: Tensor
    box_deltas: Tensor
    dir_logits: Tensor | None


def anchor_classes_for(cfg: AnchorHeadConfig, class_names: list[str]) -> list[AnchorClassConfig]:
    """The anchor settings of each run class, in class order (error if one is missing)."""
    by_name = {a.class_name: a for a in cfg.anchors}
    missing = [c for c in class_names if c not in by_name]
    if missing:
        raise ValueError(
            f"anchor_head.anchors has no entry for {missing} (has {sorted(by_name)})"
        )
    return [by_name[c] for c in class_names]


class AnchorHead(nn.Module):
    """1x1 conv heads + anchor targets, losses and decoding."""

    def __init__(self, in_channels: int, class_names: list[str], cfg: AnchorHeadConfig):
        super().__init__()
        self.cfg = cfg
        self.class_cfgs = anchor_classes_for(cfg, class_names)
        self.num_classes = len(class_names)
        self.anchor_cache = AnchorCache(self.class_cfgs, cfg.align_center)
        a = self.anchor_cache.num_per_location
        self.num_per_location = a
        self.coder = ResidualCoder()
        self.conv_cls = nn.Conv2d(in_channels, a * self.num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, a * 7, 1)
        self.conv_dir = nn.Conv2d(in_channels, a * NUM_DIR_BINS, 1) if cfg.use_direction_classifier else None
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - FOCAL_PRIOR) / FOCAL_PRIOR))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=BOX_INIT_STD)

    # ------------------------------------------------------------------ predict

    def forward(self, spatial: Tensor) -> AnchorPreds:
        """(B, C, H8, W8) -> per-anchor outputs in ``(y, x, a)`` order.

        The three 1x1 convs run as one GEMM over the channels-last view of the map
        (same parameters, same results as three ``Conv2d`` calls): the 512-channel map
        is read once instead of three times and no output needs a permuting copy.
        """
        b, c, h, w = spatial.shape
        convs = [self.conv_cls, self.conv_box] + ([self.conv_dir] if self.conv_dir is not None else [])
        weight = torch.cat([m.weight.view(m.out_channels, c) for m in convs])  # (sum Cout, C)
        bias = torch.cat([m.bias for m in convs])
        out = F.linear(spatial.permute(0, 2, 3, 1), weight, bias)  # (B, H8, W8, sum Cout)
        parts = out.split([m.out_channels for m in convs], dim=-1)
        a = self.num_per_location
        cls = parts[0].reshape(b, h * w * a, self.num_classes)  # (B, H8*W8*A, K)
        box = parts[1].reshape(b, h * w * a, 7)
        dirs = parts[2].reshape(b, h * w * a, NUM_DIR_BINS) if self.conv_dir is not None else None
        return AnchorPreds(cls, box, dirs)

    def anchors(self, spatial: Tensor, point_cloud_range) -> AnchorSet:
        """The anchors of a (B, C, H8, W8) map over ``point_cloud_range``, at least float32
        (a half-precision map under autocast must not round the anchor centres)."""
        return self.anchor_cache(tuple(spatial.shape[2:]), point_cloud_range, spatial.device,
                                 torch.promote_types(spatial.dtype, torch.float32))

    # ------------------------------------------------------------------ train

    def assign_targets(self, anchors: AnchorSet, gt_boxes: Tensor, gt_labels: Tensor) -> AnchorTargets:
        thresholds = [(c.matched_threshold, c.unmatched_threshold) for c in self.class_cfgs]
        return assign_anchor_targets(anchors.boxes, anchors.labels, gt_boxes, gt_labels, thresholds,
                                     self.cfg.iou_type, self.cfg.force_match_best)

    def loss(self, preds: AnchorPreds, targets: AnchorTargets, anchors: AnchorSet
             ) -> tuple[Tensor, Tensor, Tensor | None]:
        """(cls, box, dir) losses, each summed and divided by M_pos (unweighted); computed in
        float32 or wider even when autocast gave half-precision outputs."""
        preds = AnchorPreds(*(None if t is None else t.to(torch.promote_types(t.dtype, torch.float32))
                              for t in (preds.cls_logits, preds.box_deltas, preds.dir_logits)))
        pos = targets.positive  # (B, N)
        num_pos = pos.sum()
        cls_t = F.one_hot(targets.labels.clamp(min=0), self.num_classes + 1)[..., 1:]
        cls_t = cls_t.to(preds.cls_logits.dtype)  # (B, N, K); background / ignored: all zero
        cls = sigmoid_focal_loss(preds.cls_logits, cls_t, self.cfg.focal_alpha, self.cfg.focal_gamma)
        l_cls = weighted_sum(cls, targets.cared.to(cls.dtype), num_pos)

        pos_f = pos.to(preds.box_deltas.dtype)
        anchor_boxes = anchors.boxes.unsqueeze(0).expand_as(targets.gt_boxes)
        # residuals of the positives only (the coder's log-sizes need real boxes)
        box_t = torch.zeros_like(preds.box_deltas)
        if bool(pos.any()):
            box_t[pos] = self.coder.encode(targets.gt_boxes[pos], anchor_boxes[pos]).to(box_t.dtype)
        pred_s, tgt_s = add_sin_difference(preds.box_deltas, box_t)
        weights = preds.box_deltas.new_tensor(self.cfg.code_weights)
        box = smooth_l1(pred_s, tgt_s, self.cfg.smooth_l1_beta) * weights  # (B, N, 7)
        l_box = weighted_sum(box.sum(dim=-1), pos_f, num_pos)

        l_dir = None
        if preds.dir_logits is not None:
            dir_t = direction_targets(targets.gt_boxes[..., 6], offset=self.cfg.dir_offset,
                                      num_bins=NUM_DIR_BINS)  # (B, N)
            ce = F.cross_entropy(preds.dir_logits.reshape(-1, NUM_DIR_BINS), dir_t.reshape(-1),
                                 reduction="none").view_as(pos_f)
            l_dir = weighted_sum(ce, pos_f, num_pos)
        return l_cls, l_box, l_dir

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def decode(self, preds: AnchorPreds, anchors: AnchorSet) -> tuple[Tensor, Tensor]:
        """Boxes (B, N, 7) and class probabilities (B, N, K) of every anchor."""
        b = preds.box_deltas.shape[0]
        anchor_boxes = anchors.boxes.unsqueeze(0).expand(b, -1, -1)
        deltas = preds.box_deltas.detach().float()
        dir_labels = None
        if preds.dir_logits is not None:
            dir_labels = preds.dir_logits.detach().argmax(dim=-1).reshape(-1)  # (B*N,)
        boxes = self.coder.decode(deltas.reshape(-1, 7), anchor_boxes.reshape(-1, 7).float(), dir_labels,
                                  self.cfg.dir_offset, self.cfg.dir_limit_offset, NUM_DIR_BINS)
        boxes = boxes.view(b, -1, 7)
        scores = torch.sigmoid(preds.cls_logits.detach().float())
        return boxes, scores


@dataclass
class AnchorRPNPreds:
    """:class:`AnchorProposalHead` predictions: the per-anchor outputs and their anchors."""

    preds: AnchorPreds
    anchors: AnchorSet


class AnchorProposalHead(ProposalHead):
    """Part-A²-anchor's proposal head: ``unet.encoded`` -> BEV map -> 2D RPN (B, 512, H8, W8)
    -> :class:`AnchorHead` -> every anchor's box -> proposal layer.

    The candidates are the B * N anchors of the batch, each with its best class's
    probability and that class (labels 1..K); the loss uses the anchor targets of the GT
    boxes, not the point targets.
    """

    def __init__(self, bev: BEVEncoder, rpn: RPNBackbone2D, anchor_head: AnchorHead,
                 proposal_layer: ProposalLayer, loss_weights: LossWeights):
        super().__init__()
        self.bev = bev
        self.rpn = rpn
        self.anchor_head = anchor_head
        self.proposal_layer = proposal_layer
        self.loss_weights = loss_weights

    def forward(self, unet: UNetOutput, points: PointOutputs, batch: Batch) -> AnchorRPNPreds:
        spatial = self.rpn(self.bev(unet.encoded))  # (B, 512, H8, W8)
        preds = self.anchor_head(spatial)
        return AnchorRPNPreds(preds, self.anchor_head.anchors(spatial, batch.point_cloud_range))

    def loss(self, preds: AnchorRPNPreds, points: PointOutputs, targets: PointTargets,
             batch: Batch) -> Losses:
        w = self.loss_weights
        at = self.anchor_head.assign_targets(preds.anchors, batch.gt_boxes, batch.gt_labels)
        l_cls, l_box, l_dir = self.anchor_head.loss(preds.preds, at, preds.anchors)
        losses = Losses(rpn_cls=w.rpn_cls * l_cls, rpn_box=w.rpn_box * l_box)
        if l_dir is not None:
            losses.rpn_dir = w.rpn_box * w.rpn_dir * l_dir
        return losses

    @torch.no_grad()
    def propose(self, preds: AnchorRPNPreds, points: PointOutputs, batch: Batch
                ) -> tuple[Candidates, Proposals]:
        boxes, probs = self.anchor_head.decode(preds.preds, preds.anchors)  # (B, N, 7), (B, N, K)
        b, n = boxes.shape[:2]
        scores, labels = probs.max(dim=-1)
        boxes, scores, labels = boxes.reshape(-1, 7), scores.reshape(-1), labels.reshape(-1) + 1
        cand = Candidates(boxes, scores, labels, torch.arange(b, device=boxes.device).repeat_interleave(n))
        return cand, self.proposal_layer(cand.boxes, cand.scores, cand.labels, cand.batch_idx,
                                         batch.batch_size)
