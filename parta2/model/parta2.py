"""The Part-A² detector, built from parts by :func:`parta2.model.builder.build_model`.

Data flow (shape shorthand of ``parta2.structures``)::

    Batch ─ SparseUNet ─ point features (P, C) ─ PointHead ─ PointOutputs (seg, part)
      │          └ encoder x4 (stride 8)
      │  proposal head (:class:`~parta2.model.proposal_head.ProposalHead`):
      │    anchor: BEVEncoder ─ RPNBackbone2D ─ AnchorHead ─ boxes/scores per anchor ─┐
      │    free:   FreeHead(point features, seg scores) ─ one box per point ──────────┤
      │                                                          ProposalLayer (no grad)
      │                                                                Proposals (B, R)
      └──────────────── roi_head(points, proposals, batch) ─ Losses | list[Detections]

Stage-II plug-in (``self.roi_head``, an ``nn.Module`` or None). Its interface::

    roi_head(points: PointOutputs, proposals: Proposals, batch: Batch)
        training -> Losses with roi_score / roi_box / roi_corner set (weighted,
                    normalised; the other terms None)
        eval     -> list[Detections], one per frame (boxes, scores, labels,
                    names, frame_id; point/proposal fields may be left None,
                    :meth:`PartA2.forward` fills them from stage I)

``proposals`` come from the proposal layer in the module's mode: ``proposal.train``
(up to 512 RoIs, NMS 0.8) in training, ``proposal.test`` (100, NMS 0.7/0.85)
in eval. ``points.features`` are the decoder features (C = 16 anchor, 128
free), ``points.part_locs`` / ``points.seg_scores`` the sigmoid outputs (no
grad). Points are the voxel centres in ``batch.voxel_coords`` order.
Without a RoI head (``stage_one_only``, or stage II not built), eval
detections are the test proposals with score >= ``roi_head.score_threshold``,
at most ``roi_head.max_detections`` per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from parta2.model.backbone import SparseUNet
from parta2.model.config import ModelConfig
from parta2.model.point_head import PointHead, PointTargets
from parta2.model.proposal_head import Candidates, ProposalHead
from parta2.structures import Batch, Detections, Losses, PointOutputs, Proposals

__all__ = ["PartA2", "StageOneOutput"]


@dataclass
class StageOneOutput:
    """What stage I produces for one batch.

    Attributes:
        points: per-point predictions (voxel centres).
        boxes / scores / labels / batch_idx: every stage-I candidate box (one
            per anchor of every frame, or one per point), (N, 7), (N,), (N,),
            (N,) — no grad.
        proposals: the proposal layer's output, or None when not needed
            (training without a RoI head).
        losses: stage-I loss terms (training) or None.
        point_targets: the point targets (training) or None.
    """

    points: PointOutputs
    boxes: Tensor
    scores: Tensor
    labels: Tensor
    batch_idx: Tensor
    proposals: Proposals | None
    losses: Losses | None
    point_targets: PointTargets | None


class PartA2(nn.Module):
    """Part-A² net (paper §3); ``forward(batch)`` -> Losses (train) or list[Detections] (eval).

    Args:
        cfg: gives the point-head loss weights (``loss.seg`` / ``loss.part``) and the
            stage-I-only detection settings (``roi_head.score_threshold`` / ``max_detections``).
        class_names: label k is ``class_names[k - 1]``.
        backbone, point_head: the parts both variants share.
        proposal_head: the box branch (:mod:`parta2.model.proposal_head`). Its children are
            registered as this module's own — ``bev``, ``rpn``, ``anchor_head`` or
            ``free_head``, then ``proposal_layer``: the checkpoint layout — and the head
            itself is kept unregistered (:meth:`train` sets its mode).
        roi_head: stage II, or None (stage I only).
    """

    def __init__(self, cfg: ModelConfig, class_names: list[str], backbone: SparseUNet,
                 point_head: PointHead, proposal_head: ProposalHead, roi_head: nn.Module | None = None):
        super().__init__()
        if not class_names:
            raise ValueError("class_names must not be empty")
        self.cfg = cfg
        self.class_names = list(class_names)
        self.backbone = backbone
        self.point_head = point_head
        if [*proposal_head.parameters(recurse=False), *proposal_head.buffers(recurse=False)]:
            raise ValueError("a proposal head keeps its parameters and buffers in submodules")
        for name, part in proposal_head.named_children():
            if hasattr(self, name) or name == "roi_head":
                raise ValueError(f"proposal head part {name!r} clashes with a PartA2 attribute")
            self.add_module(name, part)
        object.__setattr__(self, "proposal_head", proposal_head)
        self.roi_head = roi_head

    def train(self, mode: bool = True) -> PartA2:
        super().train(mode)
        self.proposal_head.training = mode
        return self

    # ------------------------------------------------------------------ stage I

    def forward_stage_one(self, batch: Batch, need_proposals: bool | None = None) -> StageOneOutput:
        """Backbone, point head, proposal head (+ losses in training) and proposals."""
        cfg = self.cfg
        if need_proposals is None:
            need_proposals = (not self.training) or self.roi_head is not None
        batch_idx = batch.voxel_coords[:, 0].long()
        unet = self.backbone(batch.voxel_features, batch.voxel_coords, batch.spatial_shape,
                             batch.batch_size)
        points = self.point_head(unet.point_features, batch.voxel_centers, batch_idx)
        targets = None
        losses = Losses() if self.training else None
        if self.training:
            targets = self.point_head.assign_targets(batch.voxel_centers, batch_idx, batch.gt_boxes,
                                                     batch.gt_labels)
            l_seg, l_part = self.point_head.loss(points, targets)
            losses.seg = cfg.loss.seg * l_seg
            losses.part = None if l_part is None else cfg.loss.part * l_part

        preds = self.proposal_head(unet, points, batch)
        if self.training:
            for name, value in self.proposal_head.loss(preds, points, targets, batch).terms().items():
                setattr(losses, name, value)
        proposals = None
        if need_proposals:
            cand, proposals = self.proposal_head.propose(preds, points, batch)
        else:
            none = batch_idx.new_zeros(0)
            cand = Candidates(batch.voxel_centers.new_zeros(0, 7), batch.voxel_centers.new_zeros(0),
                              none, none)
        return StageOneOutput(points=points, boxes=cand.boxes, scores=cand.scores,
                              labels=cand.labels, batch_idx=cand.batch_idx, proposals=proposals,
                              losses=losses, point_targets=targets)

    # ------------------------------------------------------------------ full model

    def forward(self, batch: Batch) -> Losses | list[Detections]:
        s1 = self.forward_stage_one(batch)
        if self.roi_head is None:
            if self.training:
                return s1.losses
            return self.stage_one_detections(s1, batch)
        out = self.roi_head(s1.points, s1.proposals, batch)
        if self.training:
            merged = s1.losses
            for name, value in out.terms().items():
                setattr(merged, name, value)
            return merged
        return self.attach_stage_one(out, s1, batch)

    # ------------------------------------------------------------------ eval helpers

    @torch.no_grad()
    def stage_one_detections(self, s1: StageOneOutput, batch: Batch) -> list[Detections]:
        """Detections = test proposals above ``roi_head.score_threshold`` (stage-I-only model)."""
        assert s1.proposals is not None
        p = s1.proposals
        thr = self.cfg.roi_head.score_threshold
        cap = self.cfg.roi_head.max_detections
        dets = []
        for b in range(batch.batch_size):
            keep = p.valid[b] & (p.roi_scores[b] >= thr)
            idx = torch.nonzero(keep).squeeze(1)[:cap]  # already by descending score
            dets.append(Detections(
                boxes=p.rois[b, idx], scores=p.roi_scores[b, idx], labels=p.roi_labels[b, idx],
                names=self.class_names, frame_id=_frame_id(batch, b),
            ))
        return self.attach_stage_one(dets, s1, batch)

    @torch.no_grad()
    def attach_stage_one(self, dets: list[Detections], s1: StageOneOutput, batch: Batch
                         ) -> list[Detections]:
        """Fill each frame's per-point outputs and proposals where the detections leave them None."""
        pts = s1.points
        for b, det in enumerate(dets):
            rows = pts.batch_idx == b
            if det.point_coords is None:
                det.point_coords = pts.coords[rows]
            if det.point_seg_scores is None:
                det.point_seg_scores = pts.seg_scores[rows]
            if det.point_part_locs is None:
                det.point_part_locs = pts.part_locs[rows]
            if det.proposals is None and s1.proposals is not None:
                valid = s1.proposals.valid[b]
                det.proposals = s1.proposals.rois[b][valid]
                det.proposal_scores = s1.proposals.roi_scores[b][valid]
            if not det.frame_id:
                det.frame_id = _frame_id(batch, b)
        return dets


def _frame_id(batch: Batch, b: int) -> str:
    return batch.frame_ids[b] if b < len(batch.frame_ids) else ""

