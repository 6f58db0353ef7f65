"""Anchor-free bin-based proposal head of Part-A²-free (paper §3.1.3, eqs. eqn:bin-based, ort_loss).

Shape shorthand: P stage-I points, C decoder channels (128), K classes,
Cb = ``BinCoder.num_channels`` = 4 Bx + 2 Bh + 4 (76 with S = 3 m, delta = 0.5 m,
12 heading bins; layout in :class:`~parta2.geometry.coders.BinCoder`).

Every point predicts one box from its decoder feature (a per-point MLP):
x and y of the centre as a bin in the search range ``[-S, S)`` around the
point plus a residual in that bin, the heading as one of 12 bins over 2 pi
plus a residual, z as an offset from the point and the sizes as log-ratios
to the class mean size. The class of a point's box is the argmax of the
multi-class segmentation head, its score that class's sigmoid probability.

Loss (paper eq. reg_loss, ``L_box``), on foreground points only, divided by
``N_pos``::

    sum_{u in x, y, heading} CE(bin_u) + smoothL1(res_u of the GT bin)
  + sum_{v in z, l, w, h}    smoothL1(res_v)

The x and y terms count only for points whose box centre lies within the search
range ``[-S, S)`` of them (``BinTargets.in_range``): the far end of a long object
(a 10 m truck's bumper is 5 m from its centre) has no right centre bin.

``free_head.coder: residual`` replaces the bins by OpenPCDet's ``PointResidualCoder``
(:class:`~parta2.geometry.coders.PointResidualCoder`, 8 outputs per point; its Part-A2-free):
the loss is then the smooth-L1 of the 8 codes of the foreground points over ``N_pos``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from parta2.geometry.coders import BinCoder, PointResidualCoder, take_bin
from parta2.model.backbone import UNetOutput
from parta2.model.config import FreeHeadConfig, LossWeights
from parta2.model.losses import smooth_l1, weighted_sum
from parta2.model.point_head import PointTargets, make_mlp
from parta2.model.proposal_head import Candidates, ProposalHead
from parta2.model.proposal_layer import ProposalLayer
from parta2.structures import Batch, Losses, PointOutputs, Proposals

__all__ = ["FreeHead", "FreeProposalHead", "mean_sizes_for"]


def mean_sizes_for(cfg: FreeHeadConfig, class_names: list[str]) -> list[tuple[float, float, float]]:
    """The mean (l, w, h) of each run class, in class order (error if one is missing)."""
    by_name = {m.class_name: tuple(m.size) for m in cfg.mean_sizes}
    missing = [c for c in class_names if c not in by_name]
    if missing:
        raise ValueError(f"free_head.mean_sizes has no entry for {missing} (has {sorted(by_name)})")
    return [by_name[c] for c in class_names]


class FreeHead(nn.Module):
    """Per-point bin-based box branch + its loss and decoding."""

    def __init__(self, in_channels: int, class_names: list[str], cfg: FreeHeadConfig):
        super().__init__()
        self.cfg = cfg
        self.residual = cfg.coder == "residual"
        self.coder = (PointResidualCoder() if self.residual else
                      BinCoder(cfg.loc_scope, cfg.loc_bin_size, cfg.num_heading_bins))
        self.register_buffer("mean_sizes", torch.tensor(mean_sizes_for(cfg, class_names)),
                             persistent=False)  # (K, 3)
        self.box = make_mlp(in_channels, tuple(cfg.fc_channels), self.coder.num_channels)

    def forward(self, features: Tensor) -> Tensor:
        """(P, C) decoder features -> (P, Cb) raw bin-coder outputs."""
        return self.box(features)

    def loss(self, preds: Tensor, points: PointOutputs, targets: PointTargets) -> Tensor:
        """L_box / N_pos (unweighted; see the module docstring). 0 with grad if no foreground."""
        fg = targets.foreground
        num_pos = targets.num_foreground
        if not bool(fg.any()):
            return preds.sum() * 0.0
        gt = targets.gt_boxes[fg]
        if self.residual:
            t = self.coder.encode(gt, points.coords[fg],
                                  self.mean_sizes[targets.labels[fg] - 1].to(gt.dtype))
            loss = smooth_l1(preds[fg], t.to(preds.dtype), self.cfg.smooth_l1_beta).sum(dim=1)
            return weighted_sum(loss, torch.ones_like(loss), num_pos)
        p = self.coder.split(preds[fg])
        t = self.coder.encode(points.coords[fg], gt, self.mean_sizes[targets.labels[fg] - 1].to(gt.dtype))
        beta = self.cfg.smooth_l1_beta
        centre = (
            F.cross_entropy(p.x_logits, t.bin_x, reduction="none")
            + F.cross_entropy(p.y_logits, t.bin_y, reduction="none")
            + smooth_l1(take_bin(p.x_res, t.bin_x), t.res_x, beta)
            + smooth_l1(take_bin(p.y_res, t.bin_y), t.res_y, beta)
        )  # (P_fg,)
        # A point farther than S from its box centre (along x or y) has no centre bin: its
        # clamped target would teach the border bin with a wrong residual, so only its heading,
        # z and size terms count.
        centre = torch.where(t.in_range, centre, torch.zeros_like(centre))
        loss = (
            centre
            + F.cross_entropy(p.heading_logits, t.bin_heading, reduction="none")
            + smooth_l1(take_bin(p.heading_res, t.bin_heading), t.res_heading, beta)
            + smooth_l1(p.z_res, t.res_z, beta)
            + smooth_l1(p.size_res, t.res_size, beta).sum(dim=1)
        )  # (P_fg,)
        return weighted_sum(loss, torch.ones_like(loss), num_pos)

    @torch.no_grad()
    def decode(self, preds: Tensor, points: PointOutputs) -> tuple[Tensor, Tensor, Tensor]:
        """One box per point: boxes (P, 7), scores (P,), labels (P,) int64 1..K.

        The class is the argmax of the multi-class segmentation, the score its probability.
        """
        # argmax of the logits, not of the probabilities: sigmoid saturates to equal values
        logits, cls = points.seg_logits.detach().float().max(dim=1)  # (P,)
        scores = torch.sigmoid(logits)
        coords = points.coords.detach().float()
        sizes = self.mean_sizes[cls].to(coords.dtype)
        if self.residual:
            boxes = self.coder.decode(preds.detach().float(), coords[:, :3], sizes)
        else:
            boxes = self.coder.decode(coords, preds.detach().float(), sizes)
        return boxes, scores, cls + 1


class FreeProposalHead(ProposalHead):
    """Part-A²-free's proposal head: ``points.features`` (P, C) -> :class:`FreeHead` -> one box
    per point (the candidates, N = P, batch index = the point's frame) -> proposal layer."""

    def __init__(self, free_head: FreeHead, proposal_layer: ProposalLayer, loss_weights: LossWeights):
        super().__init__()
        self.free_head = free_head
        self.proposal_layer = proposal_layer
        self.loss_weights = loss_weights

    def forward(self, unet: UNetOutput, points: PointOutputs, batch: Batch) -> Tensor:
        """(P, Cb) raw bin-coder outputs."""
        return self.free_head(points.features)

    def loss(self, preds: Tensor, points: PointOutputs, targets: PointTargets, batch: Batch) -> Losses:
        return Losses(point_box=self.loss_weights.point_box * self.free_head.loss(preds, points, targets))

    @torch.no_grad()
    def propose(self, preds: Tensor, points: PointOutputs, batch: Batch
                ) -> tuple[Candidates, Proposals]:
        cand = Candidates(*self.free_head.decode(preds, points), points.batch_idx)
        return cand, self.proposal_layer(cand.boxes, cand.scores, cand.labels, cand.batch_idx,
                                         batch.batch_size)
