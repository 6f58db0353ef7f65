"""The detector of a :class:`~parta2.model.config.ModelConfig`, assembled from its parts.

The one place that knows the two variants: ``cfg.variant`` picks the proposal head
(:class:`~parta2.model.anchor_head.AnchorProposalHead` or
:class:`~parta2.model.free_head.FreeProposalHead`) and the class sizes stage II pools
with (the anchor sizes, or the free head's mean sizes).

The parts are made in a fixed order — RoI head, backbone, point head, proposal head —
which fixes the random initialisation of a seed (and so old runs' results).
"""

from __future__ import annotations

from parta2.model.anchor_head import AnchorHead, AnchorProposalHead, anchor_classes_for
from parta2.model.backbone import BEVEncoder, NormConfig, RPNBackbone2D, SparseUNet
from parta2.model.config import ModelConfig
from parta2.model.free_head import FreeHead, FreeProposalHead, mean_sizes_for
from parta2.model.parta2 import PartA2
from parta2.model.point_head import PointHead
from parta2.model.proposal_head import ProposalHead
from parta2.model.proposal_layer import ProposalLayer
from parta2.model.roi_head import build_roi_head
from parta2.sparse import set_gemm_precision

__all__ = ["build_model", "build_proposal_head", "class_sizes"]


def class_sizes(cfg: ModelConfig, class_names: list[str]) -> list[tuple[float, float, float]]:
    """Mean (l, w, h) per class, in class order: the anchor sizes (anchor variant) or the
    bin coder's priors ``free_head.mean_sizes`` (error if a class has none)."""
    if cfg.variant == "anchor":
        return [tuple(a.size) for a in anchor_classes_for(cfg.anchor_head, class_names)]
    return mean_sizes_for(cfg.free_head, class_names)


def _norm(cfg: ModelConfig) -> NormConfig:
    return NormConfig(eps=cfg.bn_eps, momentum=cfg.bn_momentum)


def build_proposal_head(cfg: ModelConfig, class_names: list[str], backbone: SparseUNet
                        ) -> ProposalHead:
    """The proposal head of ``cfg.variant`` on top of ``backbone``."""
    norm = _norm(cfg)
    if cfg.variant == "anchor":
        bev = BEVEncoder(cfg.backbone.encoder_channels[-1], cfg.backbone, norm)
        rpn = RPNBackbone2D(bev.out_channels, cfg.rpn, norm)
        head = AnchorHead(rpn.out_channels, class_names, cfg.anchor_head)
        return AnchorProposalHead(bev, rpn, head, ProposalLayer(cfg.proposal), cfg.loss)
    free = FreeHead(backbone.out_channels, class_names, cfg.free_head)
    return FreeProposalHead(free, ProposalLayer(cfg.proposal), cfg.loss)


def build_model(cfg: ModelConfig, class_names: list[str]) -> PartA2:
    """The detector of ``cfg`` for ``class_names`` (label k = class_names[k-1]).

    Stage II is :func:`parta2.model.roi_head.build_roi_head` unless ``cfg.stage_one_only``.
    """
    if not class_names:
        raise ValueError("class_names must not be empty")
    roi_head = None if cfg.stage_one_only else build_roi_head(cfg, class_names,
                                                              class_sizes(cfg, class_names))
    backbone = SparseUNet(cfg.backbone, _norm(cfg))
    point_head = PointHead(backbone.out_channels, len(class_names), cfg.point_head,
                           cfg.use_part_supervision)
    model = PartA2(cfg, class_names, backbone, point_head,
                   build_proposal_head(cfg, class_names, backbone), roi_head)
    set_gemm_precision(model, cfg.sparse_gemm)
    return model
