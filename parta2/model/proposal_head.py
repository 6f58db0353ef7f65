"""The stage-I proposal-head interface: what :class:`~parta2.model.parta2.PartA2` needs from
the part that turns backbone and point-head outputs into 3D proposals (paper §3.1.3).

Implementations: :class:`~parta2.model.anchor_head.AnchorProposalHead` (Part-A²-anchor:
BEV map, 2D RPN, anchor head, proposal layer) and
:class:`~parta2.model.free_head.FreeProposalHead` (Part-A²-free: the per-point bin-based
head, proposal layer); :func:`parta2.model.builder.build_model` picks one by
``cfg.variant``. Shape shorthand: B batch, P stage-I points (the voxel centres, in
``batch.voxel_coords`` order), N candidate boxes of the batch, R RoIs per frame, K classes.
Boxes are LiDAR boxes ``(x, y, z, l, w, h, heading)``, labels 1..K (k = ``class_names[k-1]``).

One step of stage I, in this order (training calls ``loss``; ``propose`` is called
whenever proposals are needed, in either mode)::

    preds = head(unet, points, batch)                        # with grad, head-specific
    losses = head.loss(preds, points, point_targets, batch)  # training
    candidates, proposals = head.propose(preds, points, batch)  # no grad

Parameters live in the head's submodules only: ``PartA2`` registers the head's children
as its own (checkpoint keys ``anchor_head.*``, ``free_head.*``, not
``proposal_head.anchor_head.*``), so a head must not hold parameters or buffers itself,
and its children's names must not clash with ``backbone`` / ``point_head`` / ``roi_head``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from parta2.model.backbone import UNetOutput
from parta2.model.point_head import PointTargets
from parta2.structures import Batch, Losses, PointOutputs, Proposals

__all__ = ["Candidates", "ProposalHead"]


@dataclass
class Candidates:
    """Every stage-I box of a batch before the proposal layer (no grad).

    Attributes:
        boxes: (N, 7) decoded LiDAR boxes (one per anchor of every frame, or one per point).
        scores: (N,) score in [0, 1] (sigmoid class probability).
        labels: (N,) int64 class 1..K.
        batch_idx: (N,) int64 frame of each box.
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    batch_idx: Tensor


class ProposalHead(nn.Module, ABC):
    """Stage I's box branch: predictions, their training loss, and the RoIs for stage II."""

    @abstractmethod
    def forward(self, unet: UNetOutput, points: PointOutputs, batch: Batch) -> Any:
        """Raw predictions, passed back to :meth:`loss` and :meth:`propose` as they are.

        Args:
            unet: the sparse UNet's output; ``unet.encoded`` is the stride-8 encoder
                volume (the BEV map's input), ``unet.point_features`` (P, C) the decoder.
            points: the point head's outputs on the P voxel centres (LiDAR xyz ``coords``,
                decoder ``features`` (P, C), ``seg_logits`` (P, 1 or K), sigmoid scores).
            batch: the batch (``point_cloud_range``, ``batch_size``, GT for training).
        """

    @abstractmethod
    def loss(self, preds: Any, points: PointOutputs, targets: PointTargets, batch: Batch) -> Losses:
        """The head's stage-I box terms, normalised and weighted by ``loss.*`` (the other
        terms None): ``rpn_cls`` / ``rpn_box`` / ``rpn_dir`` (anchor) or ``point_box`` (free).

        Args:
            targets: the point targets (per-point labels and GT boxes, LiDAR frame).
            batch: ``gt_boxes`` (B, M, 7) and ``gt_labels`` (B, M) for box targets.
        """

    @abstractmethod
    def propose(self, preds: Any, points: PointOutputs, batch: Batch
                ) -> tuple[Candidates, Proposals]:
        """Every candidate box and the RoIs chosen from them (no grad): Proposals with
        (B, R, 7) ``rois``, R the ``proposal.train`` / ``proposal.test`` ``post_max`` of
        the module's mode."""
