"""Stage-I proposal layer: score filter -> top-k -> rotated BEV NMS -> at most R RoIs per frame.

Shape shorthand: N candidate boxes of the whole batch (anchors of every frame,
or stage-I points), B batch, R = ``post_max`` of the mode (512 train, 100 test).

Train and test settings sit side by side in :class:`~parta2.model.config.ProposalConfig`
and are picked by ``self.training`` (detectron2 ``rpn.py`` style). The layer
works without gradient: the RoIs are constants for stage II. Boxes or scores
that are not finite (a diverged network) are dropped, never proposed. NMS is
class-agnostic (OpenPCDet) unless ``multiclass_nms``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from parta2 import intra_op
from parta2.capture import capturing
from parta2.geometry import nms_bev, nms_bev_multiclass
from parta2.geometry.nms import nms_bev_graph
from parta2.model.config import NMSConfig, ProposalConfig
from parta2.structures import Proposals

__all__ = ["ProposalLayer", "select_proposals"]


@torch.no_grad()
def select_proposals(boxes: Tensor, scores: Tensor, labels: Tensor, cfg: NMSConfig,
                     multiclass: bool = False) -> Tensor:
    """Indices (K,) of the boxes of *one frame* kept by the score filter, top-k and NMS.

    Args:
        boxes: (N, 7); scores: (N,) in [0, 1]; labels: (N,) int64 1..K.
    Returns:
        (K <= post_max,) int64 by descending score.
    """
    ok = torch.isfinite(scores) & torch.isfinite(boxes).all(dim=1) & (boxes[:, 3:6] > 0).all(dim=1)
    ok &= scores >= cfg.score_threshold
    idx = torch.nonzero(ok).squeeze(1)
    if capturing():
        return idx[nms_bev_graph(boxes[idx], scores[idx], float(cfg.iou_threshold), cfg.post_max,
                                 labels[idx] if multiclass else None, pre_max=cfg.pre_max)]
    if idx.numel() == 0:
        return idx
    if idx.numel() > cfg.pre_max:
        # stable: among equal scores (boxes of empty space) the lower index, as the graph's
        # NMS (nms_bev_graph) picks; topk's tie order is unspecified
        top = torch.sort(scores[idx], descending=True, stable=True).indices[: cfg.pre_max]
        idx = idx[top]
    thr = float(cfg.iou_threshold)  # resolved by ModelConfig
    b, s = boxes[idx], scores[idx]
    if multiclass:
        keep = nms_bev_multiclass(b, s, labels[idx], thr, post_max=cfg.post_max)
    else:
        keep = nms_bev(b, s, thr, post_max=cfg.post_max)
    return idx[keep[: cfg.post_max]]


class ProposalLayer(nn.Module):
    """Turns per-candidate stage-I boxes into padded :class:`~parta2.structures.Proposals`."""

    def __init__(self, cfg: ProposalConfig):
        super().__init__()
        self.cfg = cfg

    @property
    def mode(self) -> NMSConfig:
        return self.cfg.train if self.training else self.cfg.test

    @torch.no_grad()
    def forward(self, boxes: Tensor, scores: Tensor, labels: Tensor, batch_idx: Tensor,
                batch_size: int) -> Proposals:
        """
        Args:
            boxes: (N, 7) decoded stage-I boxes of all frames.
            scores: (N,) stage-I score (sigmoid) of each box.
            labels: (N,) int64 class 1..K of each box.
            batch_idx: (N,) int64 frame of each box.
            batch_size: B.
        Returns:
            Proposals with (B, R, 7) rois, (B, R) roi_scores, (B, R) roi_labels (0 = padding).
        """
        with intra_op.at_most(intra_op.SMALL_OPS, boxes.device):
            return self._select(boxes, scores, labels, batch_idx, batch_size)

    def _select(self, boxes: Tensor, scores: Tensor, labels: Tensor, batch_idx: Tensor,
                batch_size: int) -> Proposals:
        mode = self.mode
        r = mode.post_max
        rois = boxes.new_zeros(batch_size, r, 7)
        roi_scores = scores.new_zeros(batch_size, r)
        roi_labels = torch.zeros(batch_size, r, dtype=torch.int64, device=boxes.device)
        for b in range(batch_size):
            rows = torch.nonzero(batch_idx == b).squeeze(1)
            if not capturing() and rows.numel() == 0:
                continue
            keep = rows[select_proposals(boxes[rows], scores[rows], labels[rows], mode,
                                         self.cfg.multiclass_nms)]
            k = keep.shape[0]
            rois[b, :k] = boxes[keep]
            roi_scores[b, :k] = scores[keep]
            roi_labels[b, :k] = labels[keep]
        return Proposals(rois=rois.detach(), roi_scores=roi_scores.detach(), roi_labels=roi_labels)
