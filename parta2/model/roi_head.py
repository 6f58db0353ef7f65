"""Stage II of Part-A²: RoI-aware pooling, part aggregation, IoU-guided scoring, refinement.

Paper §3.2-3.4 (DESIGN.md §4 "Stage-II head"). Shape shorthand: B batch, P stage-I
points, C point-feature channels (16 anchor, 128 free), R RoIs of the batch (sorted by
frame), (X, Y, Z) the pooling grid ``roi_head.pool_size`` (14^3), U occupied RoI voxels,
F flattened feature length.

Data flow::

    points (P) + RoIs (R) ─ roiaware_pool3d, per frame, in the RoI's canonical frame
        part (R,X,Y,Z,4) = avg [part location (3), seg score]     (no grad)
        sem  (R,X,Y,Z,C) = max backbone features                  (grad to the backbone)
    ─ aggregation ─ (R, F); sparse ones: active sites = occupied voxels, SparseTensor batch
      index = RoI index, spatial shape (X, Y, Z)
        paper (§3.4, the default): G = SubM 4→C on part ‖ sem as it is → 2C;
            SubM 2C→128→128; SparseMaxPool 2×2×2 → (X/2, Y/2, Z/2); SubM 128→128→128;
            dense (R, 128, 7, 7, 7) → F = 128·343
        sparse_conv (mmdetection3d's PartA2 bbox head): part SubM 4→64→64 ‖ sem SubM
            C→64→64 → 128; SubM 128→128 ×2; max-pool; SubM 128→128→256 (the small
            synthetic configs) → F = 256·343
        fc (Table 4 ablation): concat [part, sem] (R, 4+C, X, Y, Z) flattened
    ─ shared FC 512 ×3 (Linear + BN + ReLU, dropout between; paper silent, mmdetection3d's)
    ─ score branch FC 256, 256 → 1 (logit);  box branch FC 256, 256 → 7 (residuals)

Pooled channels. The 4 "part" channels are the predicted part locations (zeroed for
points whose seg score is below ``part_score_threshold``, OpenPCDet's 0.3) and the
seg score. Without part supervision (paper Table 7, tab:exp_part) they are the *canonical
coordinates* (metres, RoI frame) instead: the average of the points' LiDAR
coordinates per voxel, moved to the canonical frame — the same as averaging the
points' canonical coordinates, the transform being affine. Empty voxels are zero and
not active.

Fixed-size pooling (paper Table 2, tab:roiaware; PointRCNN-like): every RoI is pooled with a
box of its class's mean size (``class_sizes``, given by the builder: the anchor sizes or
``free_head.mean_sizes``) at its own centre and heading; targets and decoding still use
the RoI itself.

``pool_extra_width`` (dx, dy, dz) enlarges the pooled box (the RoI, or its fixed-size
version) by that many metres per side length, centre and heading kept: the grid then
also covers the ground under the object and the points just outside the RoI. Zero
(the paper) by default; targets and decoding again use the RoI.

Training (``forward`` in train mode): sample RoIs (:mod:`parta2.model.roi_sampler`),
predict, :func:`~parta2.model.roi_losses.roi_losses` -> ``Losses(roi_score, roi_box,
roi_corner)`` (weighted by ``loss.roi_*``). Eval: every valid test proposal is scored
and refined, then per frame: score >= ``score_threshold``, class-aware rotated BEV NMS
at ``nms_threshold`` (paper 0.01), at most ``max_detections``. The score is the
sigmoid of the score logit (the IoU estimate, or the class probability for
``score_type: cls``); the label is the RoI's stage-I class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from parta2 import intra_op
from parta2 import sparse as sp
from parta2.capture import capturing
from parta2.geometry import (
    axis_flipped,
    enlarge_boxes,
    nms_bev,
    nms_bev_multiclass,
    points_to_box_frame,
)
from parta2.geometry.nms import nms_bev_graph
from parta2.model.backbone import NormConfig, subm
from parta2.model.config import LossWeights, ModelConfig, RoIHeadConfig
from parta2.model.roi_coder import decode_refinement
from parta2.model.roi_losses import roi_losses
from parta2.model.roi_sampler import RoITargets, sample_rois_for_batch
from parta2.ops import roi_point_pairs, roiaware_pool3d
from parta2.structures import Batch, Detections, Losses, PointOutputs, Proposals

__all__ = [
    "PART_CHANNELS",
    "PooledRoIs",
    "RoIPredictions",
    "pool_rois",
    "SparseAggregation",
    "FCAggregation",
    "RoIHead",
    "build_roi_head",
    "postprocess",
]

#: pooled "part" channels: part location (3) + segmentation score (1).
PART_CHANNELS = 4
#: std of the box output layer's init (OpenPCDet ``PartA2FCHead.init_weights``).
BOX_INIT_STD = 0.001


@dataclass
class PooledRoIs:
    """RoI-aware pooled volumes of R RoIs (canonical RoI frame, X along the heading).

    Attributes:
        part: (R, X, Y, Z, 4) averaged part locations (or canonical xyz) + seg score.
        features: (R, X, Y, Z, C) max-pooled backbone features.
        occupied: (R, X, Y, Z) bool, voxels with at least one point.
    """

    part: Tensor
    features: Tensor
    occupied: Tensor


@dataclass
class RoIPredictions:
    """Raw stage-II outputs: score_logits (R,), box_deltas (R, 7) (canonical residuals)."""

    score_logits: Tensor
    box_deltas: Tensor


def _check_sorted(roi_batch: Tensor) -> None:
    if capturing():
        return
    if roi_batch.numel() > 1 and not bool((roi_batch[1:] >= roi_batch[:-1]).all()):
        raise ValueError("RoIs must be sorted by frame (roi_batch non-decreasing)")


def _graph_sites(idx: Tensor, r: int, empty_rois: str) -> Tensor:
    """:class:`SparseAggregation`'s choice of sites without a data-dependent branch
    (graph capture). ``"zeros"``: the occupied sites as they are (with none, the convolutions
    give the zero volumes of the eager branch); ``"dummy_sites"``: cell (0, 0, 0) of every
    RoI instead when fewer than 3 are occupied."""
    if empty_rois != "dummy_sites":
        return idx
    dummy = torch.zeros(r, 4, dtype=idx.dtype, device=idx.device)
    dummy[:, 0] = torch.arange(r, device=idx.device)
    few = idx.new_ones(idx.shape[0]).sum() < 3  # 0-dim: fewer than 3 occupied cells
    pick = torch.cat([(~few).expand(idx.shape[0]), few.expand(r)])
    return torch.cat([idx, dummy])[pick]


def pool_rois(points: PointOutputs, pool_boxes: Tensor, roi_batch: Tensor, batch_size: int,
              cfg: RoIHeadConfig, pooled_part: str = "part", part_frame: str = "box") -> PooledRoIs:
    """RoI-aware pooling of the stage-I points of each RoI's frame.

    Args:
        points: stage-I outputs (coords (P, 3), features (P, C), seg_scores (P,),
            part_locs (P, 3) or (P, 0) without part supervision).
        pool_boxes: (R, 7) the boxes to pool in (the RoIs, or their fixed-size versions),
            sorted by frame.
        roi_batch: (R,) int64 frame of each RoI (non-decreasing).
        pooled_part: what the first 3 averaged channels hold (``roi_head.pooled_part``):
            ``"part"`` part locations, ``"canonical_xyz"`` / ``"lidar_xyz"`` the points'
            coordinates in the RoI frame / the LiDAR frame.
        part_frame: the frame of the predicted part locations (``point_head.part_frame``).
            With ``"axis"`` the pooled x and y of each RoI whose heading
            :func:`~parta2.geometry.axis_flipped` marks are turned into the RoI's own
            direction: the cell's mean over its points of ``1 - x`` where the point's part
            location is pooled (score at or above ``part_score_threshold``) and 0 where not,
            as the box frame pools ``x``, so that stage II always sees them in its RoI's frame.
    """
    _check_sorted(roi_batch)
    if pooled_part not in ("part", "canonical_xyz", "lidar_xyz"):
        raise ValueError(f"pooled_part must be 'part', 'canonical_xyz' or 'lidar_xyz', got {pooled_part!r}")
    size = tuple(int(n) for n in cfg.pool_size)
    seg = points.seg_scores.detach().unsqueeze(1)  # (P, 1)
    part = points.part_locs.detach() if pooled_part == "part" else points.coords.detach()[:, :3]
    carries = torch.ones_like(seg)  # (P, 1): the point's part location is pooled
    if pooled_part == "part" and cfg.part_score_threshold > 0:
        carries = (seg >= cfg.part_score_threshold).to(seg.dtype)
        part = part * carries.to(part.dtype)
    turn = pooled_part == "part" and part_frame == "axis"
    part_feats = torch.cat([part.to(seg.dtype), seg] + ([carries] if turn else []), dim=1)  # (P, 4|5)
    cap = cfg.pool_max_points_per_voxel
    parts, feats, occs = [], [], []
    for b in range(batch_size):
        rois_b = pool_boxes[roi_batch == b]
        if not capturing() and rois_b.shape[0] == 0:
            continue
        rows = torch.nonzero(points.batch_idx == b).squeeze(1)
        xyz = points.coords.index_select(0, rows).to(rois_b.dtype)
        pairs = roi_point_pairs(rois_b, xyz, size)  # one membership test for both poolings
        p, occ = roiaware_pool3d(rois_b, xyz, part_feats.index_select(0, rows), size, "avg", cap,
                                 pairs=pairs)
        f, _ = roiaware_pool3d(rois_b, xyz, points.features.index_select(0, rows), size, "max", cap,
                               pairs=pairs)
        parts.append(p)
        feats.append(f)
        occs.append(occ)
    r, c = pool_boxes.shape[0], points.features.shape[1]
    if not parts:
        part_v = part_feats.new_zeros(r, *size, PART_CHANNELS)
        return PooledRoIs(part_v, points.features.new_zeros(r, *size, c),
                          torch.zeros(r, *size, dtype=torch.bool, device=pool_boxes.device))
    part_v, feat_v, occ_v = torch.cat(parts), torch.cat(feats), torch.cat(occs)
    if turn:  # axis-frame x, y -> the RoI's frame: 1 - x over the cell's part-carrying points
        flip = axis_flipped(pool_boxes[:, 6]).view(r, 1, 1, 1, 1)
        xy, share = part_v[..., :2], part_v[..., PART_CHANNELS:]
        part_v = torch.cat([torch.where(flip, share - xy, xy), part_v[..., 2:PART_CHANNELS]], -1)
    if pooled_part == "canonical_xyz":  # cell-mean LiDAR xyz -> canonical xyz, empty cells stay 0
        box = pool_boxes.to(part_v.dtype).view(r, 1, 1, 1, 7)
        canon = points_to_box_frame(part_v[..., :3], box)  # (R, X, Y, Z, 3)
        canon = canon * occ_v.unsqueeze(-1).to(canon.dtype)
        part_v = torch.cat([canon, part_v[..., 3:]], dim=-1)
    return PooledRoIs(part_v, feat_v, occ_v)


def _subm_stack(cin: int, widths: tuple[int, ...], key: str, norm: NormConfig) -> nn.Sequential:
    layers, c = [], cin
    for w in widths:
        layers.append(subm(c, int(w), key, norm))
        c = int(w)
    return nn.Sequential(*layers)  # SparseConvBlocks take and return SparseTensors


class SparseAggregation(nn.Module):
    """Part aggregation by SubM convs on the occupied RoI voxels (module docstring).

    ``cfg.aggregation == "paper"``: the part branch is the single SubM conv G (4 -> C) and the
    pooled features join unchanged; ``"sparse_conv"``: the ``part_channels`` and
    ``feature_channels`` SubM stacks.
    """

    def __init__(self, feature_channels: int, cfg: RoIHeadConfig, norm: NormConfig):
        super().__init__()
        self.pool_size = tuple(int(n) for n in cfg.pool_size)
        if cfg.aggregation == "paper":
            part_widths, sem_widths = (feature_channels,), ()
        else:
            part_widths, sem_widths = tuple(cfg.part_channels), tuple(cfg.feature_channels)
        self.part = _subm_stack(PART_CHANNELS, part_widths, "roi_subm1", norm)
        self.sem = _subm_stack(feature_channels, sem_widths, "roi_subm1", norm)
        merged = (int(part_widths[-1]) if part_widths else PART_CHANNELS) + (
            int(sem_widths[-1]) if sem_widths else feature_channels)
        self.merge = _subm_stack(merged, tuple(cfg.merge_channels), "roi_subm1", norm)
        self.down = sp.SparseMaxPool3d(2, 2) if cfg.downsample else None
        c = int(cfg.merge_channels[-1]) if cfg.merge_channels else merged
        self.post = _subm_stack(c, tuple(cfg.post_pool_channels), "roi_subm2", norm)
        self.out_channels = int(cfg.post_pool_channels[-1]) if cfg.post_pool_channels else c
        self.out_shape = tuple(n // 2 for n in self.pool_size) if cfg.downsample else self.pool_size
        self.out_features = self.out_channels * math.prod(self.out_shape)
        self.empty_rois = cfg.empty_rois

    def forward(self, pooled: PooledRoIs) -> sp.SparseTensor:
        """The R volumes (C_out, X', Y', Z') as a SparseTensor (batch index = RoI); the head's
        first FC (:class:`parta2.sparse.SparseFlattenLinear`) flattens them, or ``.dense()``.

        Fewer than 3 occupied cells in the batch (``roi_head.empty_rois``): ``"zeros"`` gives
        volumes without a site (all zero) when there is no site at all (or fewer than 2 in
        training, which BatchNorm needs); ``"dummy_sites"`` convolves cell (0, 0, 0) of every
        RoI instead.
        """
        occ = pooled.occupied
        r = occ.shape[0]
        idx = occ.nonzero()  # (U, 4) [roi, x, y, z]
        if capturing():
            idx = _graph_sites(idx, r, self.empty_rois)
        elif self.empty_rois == "dummy_sites" and idx.shape[0] < 3:
            idx = torch.zeros(r, 4, dtype=idx.dtype, device=idx.device)
            idx[:, 0] = torch.arange(r, device=idx.device)
        elif idx.shape[0] < (2 if self.training else 1):
            zero = pooled.features.sum() * 0.0  # keeps the output on the graph
            return sp.SparseTensor(pooled.features.new_zeros(0, self.out_channels) + zero,
                                   idx.new_zeros(0, 4, dtype=torch.int32), self.out_shape, r)
        at = tuple(idx.unbind(1))
        x_part = sp.SparseTensor(pooled.part[at], idx.int(), self.pool_size, r)
        x_sem = x_part.replace_feature(pooled.features[at])
        p, s = self.part(x_part), self.sem(x_sem)
        x = self.merge(p.replace_feature(torch.cat([p.features, s.features], dim=1)))
        if self.down is not None:
            x = self.down(x)
        return self.post(x)


class FCAggregation(nn.Module):
    """Table 4 ablation: the pooled volumes flattened as they are (the FCs follow in the head)."""

    def __init__(self, feature_channels: int, cfg: RoIHeadConfig):
        super().__init__()
        self.out_features = (PART_CHANNELS + feature_channels) * math.prod(cfg.pool_size)

    def forward(self, pooled: PooledRoIs) -> Tensor:
        x = torch.cat([pooled.part.to(pooled.features.dtype), pooled.features], dim=-1)
        return x.permute(0, 4, 1, 2, 3).reshape(x.shape[0], -1)  # (R, (4+C) * X * Y * Z)


def _fc_stack(cin: int, widths: tuple[int, ...], dropout: float, dropout_after: str,
              norm: bool = True, sparse_input: tuple[int, tuple[int, int, int]] | None = None
              ) -> nn.Sequential:
    """Linear (no bias) + BN1d + ReLU per width (``norm=False``: Linear with bias + ReLU);
    dropout after every layer but the last (``"between"``, OpenPCDet shared FC) or after the
    first only (``"first"``, its branches). ``sparse_input`` (channels, grid): the first
    Linear is a :class:`parta2.sparse.SparseFlattenLinear` taking the SparseTensor volumes."""
    layers: list[nn.Module] = []
    c = cin
    for k, w in enumerate(widths):
        if k == 0 and sparse_input is not None:
            layers.append(sp.SparseFlattenLinear(*sparse_input, int(w), bias=not norm))
        else:
            layers.append(nn.Linear(c, int(w), bias=not norm))
        if norm:
            layers.append(nn.BatchNorm1d(int(w)))
        layers.append(nn.ReLU())
        c = int(w)
        last = k == len(widths) - 1
        if dropout > 0 and ((dropout_after == "between" and not last) or
                            (dropout_after == "first" and k == 0)):
            layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


class RoIHead(nn.Module):
    """Stage II; the ``roi_head`` plug of :class:`parta2.model.parta2.PartA2`.

    Args:
        cfg: the ``roi_head`` settings.
        aggregation: :class:`SparseAggregation` or :class:`FCAggregation`.
        class_names: label k is ``class_names[k - 1]``.
        class_sizes: (K, 3) mean (l, w, h) per class (fixed-size pooling only).
        pooled_part: what the averaged channels hold (``roi_head.pooled_part``).
        part_frame: the frame of the predicted part locations (``point_head.part_frame``).
        loss_weights: ``roi_score`` / ``roi_box`` / ``roi_corner`` weights.
    """

    def __init__(self, cfg: RoIHeadConfig, aggregation: nn.Module, class_names: list[str],
                 class_sizes: list[tuple[float, float, float]], pooled_part: str,
                 loss_weights: LossWeights, part_frame: str = "box"):
        super().__init__()
        self.cfg = cfg
        self.class_names = list(class_names)
        self.pooled_part = pooled_part
        self.part_frame = part_frame
        self.loss_weights = loss_weights
        self.register_buffer("class_sizes", torch.tensor(class_sizes, dtype=torch.float32),
                             persistent=False)  # (K, 3)
        self.aggregation = aggregation
        sparse_input = None
        if isinstance(aggregation, SparseAggregation):
            sparse_input = (aggregation.out_channels, aggregation.out_shape)
        self.shared_fc = _fc_stack(aggregation.out_features, tuple(cfg.shared_fc), cfg.dropout,
                                   "between", cfg.fc_norm, sparse_input)
        c = int(cfg.shared_fc[-1]) if cfg.shared_fc else aggregation.out_features
        self.score_fc = _fc_stack(c, tuple(cfg.cls_fc), cfg.dropout, "first", cfg.fc_norm)
        self.box_fc = _fc_stack(c, tuple(cfg.reg_fc), cfg.dropout, "first", cfg.fc_norm)
        self.score_out = nn.Linear(int(cfg.cls_fc[-1]) if cfg.cls_fc else c, 1)
        self.box_out = nn.Linear(int(cfg.reg_fc[-1]) if cfg.reg_fc else c, 7)
        for m in self.modules():  # OpenPCDet init: xavier FCs, zero biases, small box output
            if isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
            elif isinstance(m, sp.SparseFlattenLinear):  # the fans of the (F, C·K) Linear it is
                nn.init.normal_(m.weight, std=math.sqrt(2.0 / (m.in_features + m.out_features)))
            else:
                continue
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.box_out.weight, mean=0.0, std=BOX_INIT_STD)

    # ------------------------------------------------------------------ predict

    def pool_boxes(self, rois: Tensor, roi_labels: Tensor) -> Tensor:
        """The boxes the RoIs are pooled in: themselves, or class-mean-sized (fixed-size
        pooling), enlarged by ``pool_extra_width``."""
        boxes = rois
        if self.cfg.fixed_size_pooling:
            sizes = self.class_sizes.to(rois.dtype)[(roi_labels - 1).clamp(min=0)]  # (R, 3)
            boxes = torch.cat([rois[:, :3], sizes, rois[:, 6:7]], dim=1)
        if any(e != 0 for e in self.cfg.pool_extra_width):
            boxes = enlarge_boxes(boxes, self.cfg.pool_extra_width)
        return boxes

    def predict(self, points: PointOutputs, rois: Tensor, roi_labels: Tensor, roi_batch: Tensor,
                batch_size: int) -> RoIPredictions:
        """Score logits and residuals of R RoIs (R >= 1) sorted by frame."""
        with intra_op.at_most(intra_op.SMALL_OPS, rois.device):
            pooled = pool_rois(points, self.pool_boxes(rois, roi_labels), roi_batch, batch_size,
                               self.cfg, self.pooled_part, self.part_frame)
        x = self.aggregation(pooled)  # (R, F) or the SparseTensor volumes of SparseAggregation
        if isinstance(x, sp.SparseTensor) and not self.cfg.shared_fc:
            x = x.dense().reshape(x.batch_size, -1)
        x = self.shared_fc(x)  # (R, 512)
        score = self.score_out(self.score_fc(x)).squeeze(1)  # (R,)
        deltas = self.box_out(self.box_fc(x))  # (R, 7)
        return RoIPredictions(score, deltas)

    # ------------------------------------------------------------------ forward

    def forward(self, points: PointOutputs, proposals: Proposals, batch: Batch
                ) -> Losses | list[Detections]:
        if self.training:
            targets = self.assign_targets(proposals, batch)
            return self.losses(points, targets, batch.batch_size)
        return self.inference(points, proposals, batch)

    @torch.no_grad()
    def assign_targets(self, proposals: Proposals, batch: Batch) -> RoITargets:
        return sample_rois_for_batch(proposals, batch.gt_boxes, batch.gt_labels, self.cfg)

    def losses(self, points: PointOutputs, targets: RoITargets, batch_size: int) -> Losses:
        """Weighted ``roi_score`` / ``roi_box`` / ``roi_corner``; zeros (with graph) for no RoI."""
        w = self.loss_weights
        if len(targets) == 0:
            zero = sum(p.sum() for p in self.parameters()) * 0.0 + points.features.sum() * 0.0
            return Losses(roi_score=zero, roi_box=zero.clone(), roi_corner=zero.clone())
        preds = self.predict(points, targets.rois, targets.roi_labels, targets.batch_idx,
                             batch_size)
        l_score, l_box, l_corner = roi_losses(preds.score_logits, preds.box_deltas, targets,
                                              self.cfg)
        return Losses(roi_score=w.roi_score * l_score, roi_box=w.roi_box * l_box,
                      roi_corner=w.roi_corner * l_corner)

    @torch.no_grad()
    def inference(self, points: PointOutputs, proposals: Proposals, batch: Batch
                  ) -> list[Detections]:
        """Score and refine every valid proposal, then :func:`postprocess`."""
        b_idx, r_idx = torch.nonzero(proposals.valid, as_tuple=True)  # frame-major order
        rois = proposals.rois[b_idx, r_idx]
        labels = proposals.roi_labels[b_idx, r_idx]
        if not capturing() and rois.shape[0] == 0:
            boxes, scores = rois, rois.new_zeros(0)
        else:
            preds = self.predict(points, rois, labels, b_idx, batch.batch_size)
            boxes = decode_refinement(preds.box_deltas.to(rois.dtype), rois, self.cfg.wrap_heading)
            scores = torch.sigmoid(preds.score_logits.to(rois.dtype))
        with intra_op.at_most(intra_op.SMALL_OPS, boxes.device):
            return postprocess(boxes, scores, labels, b_idx, batch.batch_size, self.cfg,
                               self.class_names, batch.frame_ids)


# m. No object is smaller; a box with a size below it (an untrained model's) would be
# written to a result file (6 decimals) as size 0, which no reader accepts.
MIN_BOX_SIZE = 1e-3


@torch.no_grad()
def postprocess(boxes: Tensor, scores: Tensor, labels: Tensor, batch_idx: Tensor, batch_size: int,
                cfg: RoIHeadConfig, class_names: list[str], frame_ids: list[str] | None = None
                ) -> list[Detections]:
    """Final detections per frame: finite, every size >= ``MIN_BOX_SIZE``, score >=
    threshold, NMS (per class unless ``cfg.multiclass_nms`` is off), top-k.

    Args:
        boxes: (R, 7) refined LiDAR boxes; scores: (R,); labels: (R,) int64 1..K;
        batch_idx: (R,) frame of each box.
    Returns:
        B :class:`Detections`, each by descending score.
    """
    ok = torch.isfinite(scores) & torch.isfinite(boxes).all(dim=1)
    ok &= (boxes[:, 3:6] >= MIN_BOX_SIZE).all(dim=1)
    ok &= scores >= cfg.score_threshold
    dets = []
    for b in range(batch_size):
        idx = torch.nonzero(ok & (batch_idx == b)).squeeze(1)
        if capturing():
            keep = nms_bev_graph(boxes[idx], scores[idx], cfg.nms_threshold, cfg.max_detections,
                                 labels[idx] if cfg.multiclass_nms else None)
            idx = idx[keep]
        elif idx.numel():
            if cfg.multiclass_nms:
                keep = nms_bev_multiclass(boxes[idx], scores[idx], labels[idx], cfg.nms_threshold,
                                          post_max=cfg.max_detections)
            else:
                keep = nms_bev(boxes[idx], scores[idx], cfg.nms_threshold, post_max=cfg.max_detections)
            idx = idx[keep[: cfg.max_detections]]
        fid = frame_ids[b] if frame_ids and b < len(frame_ids) else ""
        dets.append(Detections(boxes=boxes[idx], scores=scores[idx], labels=labels[idx],
                               names=list(class_names), frame_id=fid))
    return dets


def build_roi_head(cfg: ModelConfig, class_names: list[str],
                   class_sizes: list[tuple[float, float, float]]) -> RoIHead:
    """Stage II of ``cfg``; ``class_sizes`` (K, 3) the mean (l, w, h) per class, from
    :func:`parta2.model.builder.build_model` (the variant's anchor sizes or bin-coder priors)."""
    rh = cfg.roi_head
    c = cfg.point_feature_channels
    if rh.aggregation in ("paper", "sparse_conv"):
        agg: nn.Module = SparseAggregation(c, rh, NormConfig(eps=cfg.bn_eps, momentum=cfg.bn_momentum))
    elif rh.aggregation == "fc":
        agg = FCAggregation(c, rh)
    else:
        raise ValueError(f"roi_head.aggregation must be 'paper', 'sparse_conv' or 'fc', "
                         f"got {rh.aggregation!r}")
    return RoIHead(rh, agg, class_names, class_sizes, str(rh.pooled_part), cfg.loss,
                   str(cfg.point_head.part_frame))
