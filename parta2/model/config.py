"""Typed configuration of the Part-A² model (the ``model:`` section of a run config).

Build it with ``parta2.config.from_dict(ModelConfig, cfg["model"])``; unknown
keys are errors. Defaults are the paper's (DESIGN.md §4), OpenPCDet's
(``PartA2.yaml`` / ``PartA2_free.yaml``) where the paper is silent.

A few fields default to ``None`` meaning "the variant's default"; they are
resolved in :meth:`ModelConfig.__post_init__` so that a saved config always
holds concrete values:

================================  ===================  ===================
field                             ``variant: anchor``  ``variant: free``
================================  ===================  ===================
backbone.decoder_channels         (64, 64, 32, 16)     (128, 128, 128, 128)
backbone.decoder_fusion           ``"residual"``       ``"concat"``
point_head.multiclass_seg         False                True
point_head.fc_channels            ()                   ()
proposal.test.iou_threshold       0.7                  0.85
proposal.*.score_threshold        0.0                  0.5 (foreground points)
================================  ===================  ===================

Ablation switches (paper Tables 2-9, DESIGN.md §4 last paragraph) are keys,
not code forks:

* ``stage_one_only``: no stage II; eval detections = stage-I proposals after
  the test NMS, filtered by ``roi_head.score_threshold`` and capped at
  ``roi_head.max_detections`` (paper Table 7, tab:exp_part, rows 1-2).
* ``use_part_supervision``: False removes the part-location branch and loss
  from stage I; stage II then pools canonical coordinates instead of the
  predicted part locations (paper Table 7, tab:exp_part).
* ``roi_head.fixed_size_pooling``: PointRCNN-like fixed-size RoI pooling
  instead of RoI-aware pooling (paper Table 2, tab:roiaware; semantics owned by stage II).
* ``roi_head.aggregation``: ``"paper"`` (§3.4: G(part) ‖ pooled features, then the
  sparse convs), ``"sparse_conv"`` (both volumes through SubM branches first:
  mmdetection3d's PartA2 head) or ``"fc"`` (Tables 2 and 4, tab:roiaware / tab:pa).
* ``roi_head.pool_size``: RoI grid size (Table 3, tab:roisize: 6 .. 14+).
* ``roi_head.score_type``: ``"iou"`` (IoU-guided, paper eq. iou_cls) or ``"cls"``
  (Table 8, tab:nms_score).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

__all__ = [
    "BackboneConfig",
    "RPNConfig",
    "PointHeadConfig",
    "AnchorClassConfig",
    "AnchorHeadConfig",
    "ClassSizeConfig",
    "FreeHeadConfig",
    "NMSConfig",
    "ProposalConfig",
    "RoIHeadConfig",
    "LossWeights",
    "ModelConfig",
]


@dataclass
class BackboneConfig:
    """The sparse 3D UNet (paper §3.4 "Network details", Fig. 5).

    Attributes:
        input_channels: per-voxel input features: 4 = mean x, y, z, intensity (OpenPCDet);
            3 = mean x, y, z (the paper: "the mean values of point coordinates").
        encoder_channels: widths of the four encoder levels (stride 1, 2, 4, 8).
        decoder_channels: widths of the four up-sampling blocks, from the
            coarsest to the full-resolution one (``None``: variant default).
            The last one is the width of the stage-I point features.
        decoder_fusion: ``"residual"`` — the paper's Fig. 5 block (residual
            lateral transform, concat, SubM conv + channel reduction);
            ``"concat"`` — concatenation then a SubM conv (Part-A²-free).
        bev_channels: output channels of the extra z-down sparse conv
            (kernel (3,1,1), stride (2,1,1)) on the encoder output that
            makes the BEV map (anchor variant only).
        bev_height: the z cells of that conv's output folded into channels;
            the RPN input has ``bev_channels * bev_height`` channels (256).
            A grid whose z size does not give this height is rejected with a
            message (nz of 40..55 voxels gives 2).
    """

    input_channels: Literal[3, 4] = 3
    encoder_channels: tuple[int, int, int, int] = (16, 32, 64, 64)
    decoder_channels: tuple[int, int, int, int] | None = None
    decoder_fusion: Literal["residual", "concat"] | None = None
    bev_channels: int = 128
    bev_height: int = 2


@dataclass
class RPNConfig:
    """The SECOND-style 2D RPN backbone on the BEV map (anchor variant).

    Attributes:
        layer_nums: extra 3x3 convs per block after its first conv (5, 5).
        layer_strides: stride of each block's first conv (1, 2).
        num_filters: width of each block (128, 256).
        upsample_strides: transposed-conv stride of each block's deblock, to
            bring it back to the BEV map's stride (1, 2).
        num_upsample_filters: width of each deblock (256, 256) -> concat 512.
        channels_last: run the 2D convs in ``torch.channels_last`` layout; ``"auto"``: exactly
            when the bf16 autocast runs (on an AMD Zen 2 in float32, channels-last made the
            RPN forward 10 % faster but the training backward 35-50 % slower).
        bf16_autocast: on the CPU, run the 2D RPN under bf16 autocast (fast on CPUs
            with AMX / AVX512-bf16, slow without; outputs come back in the input's dtype).
            ``"auto"``: only on a CPU with native bf16 dot products, checked when the model is
            built (:func:`parta2.machine.has_native_bf16`), float32 elsewhere — on an AMD Zen 2
            (AVX2) the KITTI RPN took 29 s in emulated bf16 against 1.8 s in float32. Ignored on CUDA,
            where the run's own AMP setting (``train.amp``) applies.
        checkpoint: in training, keep only each block's output and recompute the
            block's convolutions in the backward pass (``torch.utils.checkpoint``):
            less peak memory for one more RPN forward. BatchNorm running statistics
            then get two updates per step (precise BN re-estimates them anyway).
    """

    layer_nums: tuple[int, int] = (5, 5)
    layer_strides: tuple[int, int] = (1, 2)
    num_filters: tuple[int, int] = (128, 256)
    upsample_strides: tuple[int, int] = (1, 2)
    num_upsample_filters: tuple[int, int] = (256, 256)
    channels_last: bool | Literal["auto"] = False
    bf16_autocast: bool | Literal["auto"] = False
    checkpoint: bool = False


@dataclass
class PointHeadConfig:
    """Foreground segmentation + intra-object part location (paper §3.1.2).

    Attributes:
        fc_channels: hidden widths of the per-point MLP before each of the seg
            and part linear outputs (OpenPCDet PartA2: none).
        multiclass_seg: K sigmoid segmentation logits (one per class; needed by
            Part-A²-free to pick each point's class) instead of one foreground
            logit (``None``: variant default).
        focal_alpha / focal_gamma: focal loss of the segmentation (0.25, 2).
        gt_extra_width: (dx, dy, dz) metres added to the GT boxes; points in
            the enlarged box but not in the box are ignored by the segmentation loss.
            Zero: the paper ("all points inside the ground-truth boxes are utilized as
            positive points and others are considered as negative points"); OpenPCDet
            ignores a 0.2 m band (the small synthetic configs do).
        part_frame: the frame of the part locations (targets, predictions, and what
            stage II pools). ``"box"``: the GT box's, heading and all (the paper,
            OpenPCDet). ``"axis"``: its heading taken modulo pi, so that x and y no longer
            depend on which end is the front (``parta2.geometry.part_location_targets``);
            stage II turns the pooled x and y of each RoI into the RoI's own direction.
            Our departure, for data whose front/back cue is faint: with ``"box"`` a
            detector that cannot yet tell front from back can only answer x = y = 0.5.
    """

    fc_channels: tuple[int, ...] = ()
    multiclass_seg: bool | None = None
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    gt_extra_width: tuple[float, float, float] = (0.0, 0.0, 0.0)
    part_frame: Literal["box", "axis"] = "box"


@dataclass
class AnchorClassConfig:
    """The anchors and matching thresholds of one class.

    Attributes:
        class_name: a name of the run's class list.
        size: (l, w, h) = (dx, dy, dz) metres.
        bottom_z: z of the anchor's bottom face (LiDAR frame, metres).
        rotations: headings (radians) of the anchors of each BEV cell.
        matched_threshold / unmatched_threshold: BEV IoU >= matched is
            positive, < unmatched negative, in between ignored.
    """

    class_name: str
    size: tuple[float, float, float]
    bottom_z: float = -1.78
    rotations: tuple[float, ...] = (0.0, math.pi / 2)
    matched_threshold: float = 0.6
    unmatched_threshold: float = 0.45


def _default_anchors() -> list[AnchorClassConfig]:
    return [
        AnchorClassConfig("Car", (3.9, 1.6, 1.56), -1.78, (0.0, math.pi / 2), 0.6, 0.45),
        AnchorClassConfig("Pedestrian", (0.8, 0.6, 1.73), -1.78, (0.0, math.pi / 2), 0.5, 0.35),
        AnchorClassConfig("Cyclist", (1.76, 0.6, 1.73), -1.78, (0.0, math.pi / 2), 0.5, 0.35),
    ]


@dataclass
class AnchorHeadConfig:
    """Anchor-based proposal head (Part-A²-anchor, paper §3.1.3).

    Attributes:
        anchors: per-class anchors; the run's classes pick theirs by name.
        iou_type: BEV IoU used for matching: ``"axis_aligned"`` (boxes snapped
            to the nearest axis, as OpenPCDet) or ``"rotated"`` (exact).
        force_match_best: every GT's best anchor is positive even below the
            threshold (OpenPCDet ``MATCHED`` of the highest IoU).
        use_direction_classifier: the 2-bin direction classifier.
        dir_offset / dir_limit_offset: OpenPCDet's direction bin offsets
            (pi/4, 0): bin = floor(limit_period(heading - offset, limit, 2 pi) / pi).
        smooth_l1_beta: smooth-L1 transition (OpenPCDet 1/9).
        code_weights: per-residual weights of the box loss.
        focal_alpha / focal_gamma: anchor classification focal loss.
        align_center: anchors at the BEV cell centres (True; the paper's "each pixel ... has
            one anchor") or, as OpenPCDet's PartA2.yaml (``align_center: False``), spread
            from the range's first edge to its last, inclusive (stride ``(x1 - x0) / (W8 - 1)``).
    """

    anchors: list[AnchorClassConfig] = field(default_factory=_default_anchors)
    iou_type: Literal["axis_aligned", "rotated"] = "axis_aligned"
    force_match_best: bool = True
    use_direction_classifier: bool = True
    dir_offset: float = math.pi / 4
    dir_limit_offset: float = 0.0
    smooth_l1_beta: float = 1.0 / 9.0
    code_weights: tuple[float, float, float, float, float, float, float] = (1.0,) * 7
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    align_center: bool = True


@dataclass
class ClassSizeConfig:
    """Mean object size of one class (the bin coder's size prior).

    Attributes:
        class_name: a name of the run's class list.
        size: (l, w, h) = (dx, dy, dz) metres.
    """

    class_name: str
    size: tuple[float, float, float]


def _default_mean_sizes() -> list[ClassSizeConfig]:
    return [
        ClassSizeConfig("Car", (3.9, 1.6, 1.56)),
        ClassSizeConfig("Pedestrian", (0.8, 0.6, 1.73)),
        ClassSizeConfig("Cyclist", (1.76, 0.6, 1.73)),
    ]


@dataclass
class FreeHeadConfig:
    """Anchor-free bin-based proposal head (Part-A²-free, paper eqs. eqn:bin-based, ort_loss).

    Attributes:
        fc_channels: hidden widths of the per-point box MLP.
        loc_scope: search range S (metres) of the x/y bins (PointRCNN 3 m).
        loc_bin_size: bin size delta (metres) (PointRCNN 0.5 m).
        num_heading_bins: heading bins over 2 pi (12).
        mean_sizes: per-class mean (l, w, h), the size prior of the eq. reg_loss size residuals.
        smooth_l1_beta: smooth-L1 transition of the residual terms (PointRCNN 1.0).
        coder: ``"bins"`` — the paper's bin-based boxes (eq. eqn:bin-based); ``"residual"`` —
            OpenPCDet's ``PointResidualCoder`` (its ``PartA2_free.yaml``): 8 outputs per point,
            centre offsets scaled by the class mean size's BEV diagonal (x, y) and height (z),
            log size ratios, and the heading as (cos, sin); smooth-L1 on all 8 in training.
    """

    fc_channels: tuple[int, ...] = (256, 256)
    loc_scope: float = 3.0
    loc_bin_size: float = 0.5
    num_heading_bins: int = 12
    mean_sizes: list[ClassSizeConfig] = field(default_factory=_default_mean_sizes)
    smooth_l1_beta: float = 1.0
    coder: Literal["bins", "residual"] = "bins"


@dataclass
class NMSConfig:
    """Proposal selection of one mode.

    Attributes:
        pre_max: top-k boxes by score before NMS, per frame.
        post_max: at most this many RoIs per frame after NMS.
        iou_threshold: rotated BEV IoU of the NMS (``None``: variant default).
        score_threshold: boxes below this stage-I score are dropped first (``None``:
            variant default — Part-A²-free 0.5: the paper makes proposals only from the
            points predicted as foreground, and a free candidate's score is its point's
            segmentation probability; anchor 0: every anchor is a candidate).
    """

    pre_max: int = 9000
    post_max: int = 512
    iou_threshold: float | None = 0.8
    score_threshold: float | None = None


@dataclass
class ProposalConfig:
    """The proposal layer: train and test settings side by side.

    Attributes:
        train: OpenPCDet PartA2 TRAIN: 9000 -> NMS 0.8 -> 512.
        test: paper: 100 RoIs, NMS 0.7 (anchor) / 0.85 (free).
        multiclass_nms: NMS per class instead of class-agnostic.
    """

    train: NMSConfig = field(default_factory=lambda: NMSConfig(9000, 512, 0.8))
    test: NMSConfig = field(default_factory=lambda: NMSConfig(9000, 100, None))
    multiclass_nms: bool = False


@dataclass
class RoIHeadConfig:
    """Stage II (RoI-aware pooling + part aggregation; DESIGN.md §4 defaults).

    Attributes:
        pool_size: RoI-aware pooling grid (Lx, Ly, Lz) (14^3).
        pool_max_points_per_voxel: cap of points per RoI voxel (OpenPCDet 128).
        fixed_size_pooling: ablation (paper Table 2, tab:roiaware), see module docstring.
        pool_extra_width: metres added to the pooled box's (dx, dy, dz), centre and
            heading kept (``geometry.enlarge_boxes``); (0, 0, 0) pools in the RoI itself
            (paper, OpenPCDet). Enlarged, stage II also sees the points just outside the
            RoI: the ground below it and the rest of a car longer than its proposal.
            Targets and decoding stay relative to the RoI.
        aggregation: ``"paper"`` — §3.4: one SubM conv G lifts the 4 pooled part channels
            to the point-feature width C and is concatenated with the max-pooled features
            as they are (``Q_roi = [G(Q_part), Q_sem]``), then ``merge_channels`` SubM convs,
            the 2x2x2 max-pool to 7^3 and ``post_pool_channels`` (the paper: 128 channels at
            7^3); ``"sparse_conv"`` — both pooled volumes first go through their own SubM
            stacks (``part_channels``, ``feature_channels``; mmdetection3d's PartA2 bbox
            head, and the structure of OpenPCDet's conv_part / conv_rpn branches), then
            the same merge / pool / post stages; ``"fc"`` — flattened as they are (Tables
            2 and 4 ablations).
        part_channels: SubM widths of the part branch of ``sparse_conv`` (4 -> 64 -> 64).
        feature_channels: SubM widths of the feature branch of ``sparse_conv`` (C -> 64 -> 64).
        merge_channels: SubM widths after concat, before the 2x2x2 max-pool (128, 128).
        post_pool_channels: SubM widths after the max-pool (paper: 128 at 7^3; the
            mmdetection3d head: 128 -> 256).
        shared_fc: shared FC widths after flattening (paper silent; mmdetection3d 512 x 3).
        cls_fc / reg_fc: score and box branch FC widths.
        dropout: dropout of the FC layers.
        fc_norm: BatchNorm1d in the FC layers (paper / OpenPCDet). ``False`` gives Linear
            (with bias) + ReLU: with one frame per batch the BN statistics come from the
            RoIs of one frame, mostly copies of a handful of cars; stage II alone then
            learnt faster without BN and dropout, the whole demo not measurably
            (docs/model-stage-two.md).
        roi_per_image: RoIs sampled per frame in training (128).
        fg_fraction: foreground fraction of the sample (0.5, 1:1).
        fg_iou: 3D IoU at/above which a RoI is foreground (box-refined) (0.55).
        bg_iou_lo: OpenPCDet's hard/easy background split (0.1).
        hard_bg_ratio: fraction of backgrounds drawn from [bg_iou_lo, fg) (0.8).
        score_type: ``"iou"`` soft label (paper eq. iou_cls) or ``"cls"``.
        score_iou_lo / score_iou_hi: eq. iou_cls soft label 0 below, 1 above (0.25, 0.75).
        smooth_l1_beta: of the refinement loss.
        score_threshold: final detections below it are dropped (post-processing).
        nms_threshold: final rotated NMS IoU (paper 0.01).
        max_detections: final detections per frame.
        downsample: the 2x2x2 sparse max-pool (stride 2) between the SubM convs
            (paper: 14^3 -> 7^3; False = Table 4 (tab:pa) row 2, no down-sampling). Needs
            even pool sizes.
        sample_by_class: match a RoI only with the GT boxes of its own class
            (OpenPCDet ``SAMPLE_ROI_BY_EACH_CLASS``).
        add_gt_rois: append the GT boxes to the RoIs before sampling in training
            (detectron2 ``proposal_append_gt``; OpenPCDet's Part-A² does not: False).
        jittered_gt_rois: in training, also append this many randomly perturbed copies
            of each GT box to the RoIs (0 = none, the paper's setting). Stage II then has
            positives of every IoU from the first step on, while stage I still proposes
            few boxes near the objects. ``gt_roi_jitter`` = (centre sigma as a fraction
            of each box side, size sigma of the log scale factor, heading sigma in rad).
        part_score_threshold: pooled part locations of points whose segmentation
            score is below this are zeroed (OpenPCDet ``SEG_MASK_SCORE_THRESH`` 0.3;
            0 disables).
        corner_loss_beta: smooth-L1 transition of the corner loss (OpenPCDet 1.0 m).
        code_weights: per-residual weights of the refinement loss (all 1).
        pooled_part: the first 3 average-pooled channels: ``"part"`` the predicted part
            locations, ``"canonical_xyz"`` the points' coordinates in the RoI frame (paper
            Table 7 without part supervision), ``"lidar_xyz"`` their LiDAR coordinates as
            they are (OpenPCDet's ``DISABLE_PART``, its Part-A2-free). ``None``: ``part``
            with part supervision, ``canonical_xyz`` without.
        empty_rois: when fewer than ``3`` RoI cells of the batch hold a point: ``"zeros"``
            gives every RoI a zero feature volume (nothing to convolve); ``"dummy_sites"``
            convolves one site per RoI at cell (0, 0, 0) with that cell's pooled values, as
            OpenPCDet's ``fake_sparse_idx`` (its BatchNorm then gives the RoIs a non-zero,
            constant feature).
        multiclass_nms: final NMS per class (True) or over all classes at once
            (OpenPCDet's post-processing).
        wrap_heading: refined headings wrapped into [-pi, pi) (True) or left as decoded,
            ``roi heading + residual`` (OpenPCDet).
    """

    pool_size: tuple[int, int, int] = (14, 14, 14)
    pool_max_points_per_voxel: int = 128
    fixed_size_pooling: bool = False
    pool_extra_width: tuple[float, float, float] = (0.0, 0.0, 0.0)
    aggregation: Literal["paper", "sparse_conv", "fc"] = "paper"
    part_channels: tuple[int, ...] = (64, 64)
    feature_channels: tuple[int, ...] = (64, 64)
    merge_channels: tuple[int, ...] = (128, 128)
    post_pool_channels: tuple[int, ...] = (128, 128)
    shared_fc: tuple[int, ...] = (512, 512, 512)
    cls_fc: tuple[int, ...] = (256, 256)
    reg_fc: tuple[int, ...] = (256, 256)
    dropout: float = 0.3
    fc_norm: bool = True
    roi_per_image: int = 128
    fg_fraction: float = 0.5
    fg_iou: float = 0.55
    bg_iou_lo: float = 0.1
    hard_bg_ratio: float = 0.8
    score_type: Literal["iou", "cls"] = "iou"
    score_iou_lo: float = 0.25
    score_iou_hi: float = 0.75
    smooth_l1_beta: float = 1.0 / 9.0
    score_threshold: float = 0.1
    nms_threshold: float = 0.01
    max_detections: int = 100
    downsample: bool = True
    sample_by_class: bool = True
    add_gt_rois: bool = False
    jittered_gt_rois: int = 0
    gt_roi_jitter: tuple[float, float, float] = (0.1, 0.1, 0.15)
    part_score_threshold: float = 0.3
    corner_loss_beta: float = 1.0
    code_weights: tuple[float, float, float, float, float, float, float] = (1.0,) * 7
    pooled_part: Literal["part", "canonical_xyz", "lidar_xyz"] | None = None
    empty_rois: Literal["zeros", "dummy_sites"] = "zeros"
    multiclass_nms: bool = True
    wrap_heading: bool = True

    def __post_init__(self) -> None:
        if self.aggregation != "fc" and self.downsample and any(
            int(n) % 2 for n in self.pool_size
        ):
            raise ValueError(
                f"roi_head.pool_size {tuple(self.pool_size)} must be even with the 2x2x2 "
                "down-sampling (set roi_head.downsample: false for odd sizes)"
            )
        if not 0.0 <= self.score_iou_lo < self.score_iou_hi:
            raise ValueError("roi_head: need 0 <= score_iou_lo < score_iou_hi")
        if self.jittered_gt_rois < 0 or any(float(v) < 0 for v in self.gt_roi_jitter):
            raise ValueError("roi_head.jittered_gt_rois and gt_roi_jitter must be >= 0")
        if self.roi_per_image < 1 or self.max_detections < 1:
            raise ValueError("roi_head.roi_per_image and max_detections must be >= 1")
        if len(self.pool_extra_width) != 3 or any(float(v) < 0 for v in self.pool_extra_width):
            raise ValueError("roi_head.pool_extra_width must be three metres >= 0 (dx, dy, dz)")


@dataclass
class LossWeights:
    """Weights of the loss terms (paper L_total; each term is already normalised).

    Attributes:
        seg: L_seg (focal, normalised by the foreground count).
        part: L_part / N_pos.
        rpn_cls: anchor focal loss (normalised by the positive anchors).
        rpn_box: lambda of L_box / M_pos (anchor variant) (2.0).
        rpn_dir: beta of the direction term *inside* L_box (paper 0.1), so the
            effective weight is ``rpn_box * rpn_dir`` = 0.2 (OpenPCDet's 0.2).
        point_box: lambda of the bin-based L_box / N_pos (free variant) (2.0).
        roi_score / roi_box / roi_corner: stage-II terms (1.0 each).
    """

    seg: float = 1.0
    part: float = 1.0
    rpn_cls: float = 1.0
    rpn_box: float = 2.0
    rpn_dir: float = 0.1
    point_box: float = 2.0
    roi_score: float = 1.0
    roi_box: float = 1.0
    roi_corner: float = 1.0


_VARIANT_DEFAULTS = {
    "anchor": {
        "decoder_channels": (64, 64, 32, 16),
        "decoder_fusion": "residual",
        "multiclass_seg": False,
        "test_nms": 0.7,
        "proposal_score": 0.0,
    },
    "free": {
        "decoder_channels": (128, 128, 128, 128),
        "decoder_fusion": "concat",
        "multiclass_seg": True,
        "test_nms": 0.85,
        "proposal_score": 0.5,
    },
}


@dataclass
class ModelConfig:
    """The whole Part-A² model.

    Attributes:
        variant: ``"anchor"`` (Part-A²-anchor) or ``"free"`` (Part-A²-free).
        stage_one_only: no stage II (ablation; see the module docstring).
        use_part_supervision: the part-location branch and loss of stage I.
        bn_eps / bn_momentum: BatchNorm of the 3D and 2D backbones (OpenPCDet
            1e-3 / 0.01; short runs may want a larger momentum, e.g. 0.1).
        sparse_gemm: GEMM precision of every sparse convolution (the 3D UNet and stage II;
            torch engine): ``"float32"``; ``"bfloat16"`` (bf16 operands, float32 sums:
            ``parta2.sparse.functional``); ``"auto"``: bfloat16 on a CPU with native bf16
            dot products (AVX512-BF16 / AMX), float32 elsewhere and on CUDA, decided where
            the model runs. On an AMD Zen 5 (AVX512-BF16) the UNet forward was 1.56x
            faster on 1 thread and about even on 2, relative error of its point features
            4.7e-3 (benchmarks/RESULTS.md).
        backbone / rpn / point_head / anchor_head / free_head / proposal /
            roi_head: the sub-module settings (``rpn`` and ``anchor_head``
            are used by the anchor variant only, ``free_head`` by the free
            one).
        loss: loss weights.
    """

    variant: Literal["anchor", "free"] = "anchor"
    stage_one_only: bool = False
    use_part_supervision: bool = True
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01
    sparse_gemm: Literal["float32", "bfloat16", "auto"] = "float32"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    rpn: RPNConfig = field(default_factory=RPNConfig)
    point_head: PointHeadConfig = field(default_factory=PointHeadConfig)
    anchor_head: AnchorHeadConfig = field(default_factory=AnchorHeadConfig)
    free_head: FreeHeadConfig = field(default_factory=FreeHeadConfig)
    proposal: ProposalConfig = field(default_factory=ProposalConfig)
    roi_head: RoIHeadConfig = field(default_factory=RoIHeadConfig)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        if self.variant not in _VARIANT_DEFAULTS:
            raise ValueError(f"variant must be 'anchor' or 'free', got {self.variant!r}")
        if self.sparse_gemm not in ("float32", "bfloat16", "auto"):
            raise ValueError("sparse_gemm must be 'float32', 'bfloat16' or 'auto', got "
                             f"{self.sparse_gemm!r}")
        d = _VARIANT_DEFAULTS[self.variant]
        if self.backbone.decoder_channels is None:
            self.backbone.decoder_channels = d["decoder_channels"]
        if self.backbone.decoder_fusion is None:
            self.backbone.decoder_fusion = d["decoder_fusion"]
        if self.point_head.multiclass_seg is None:
            self.point_head.multiclass_seg = d["multiclass_seg"]
        if self.roi_head.pooled_part is None:
            self.roi_head.pooled_part = "part" if self.use_part_supervision else "canonical_xyz"
        if self.roi_head.pooled_part == "part" and not self.use_part_supervision:
            raise ValueError("roi_head.pooled_part 'part' needs use_part_supervision: true")
        for mode in (self.proposal.train, self.proposal.test):
            if mode.iou_threshold is None:
                mode.iou_threshold = d["test_nms"]
            if mode.score_threshold is None:
                mode.score_threshold = d["proposal_score"]
        if self.variant == "free" and not self.point_head.multiclass_seg:
            raise ValueError("variant 'free' needs point_head.multiclass_seg: true (class per point)")
        for name, mode in (("train", self.proposal.train), ("test", self.proposal.test)):
            if mode.pre_max < 1 or mode.post_max < 1:
                raise ValueError(f"proposal.{name}: pre_max and post_max must be >= 1")
        if not 0.0 < self.roi_head.fg_fraction <= 1.0:
            raise ValueError("roi_head.fg_fraction must be in (0, 1]")
        if min(self.roi_head.pool_size) < 1:
            raise ValueError("roi_head.pool_size must be positive")

    @property
    def point_feature_channels(self) -> int:
        """C of ``PointOutputs.features`` (the last decoder width: 16 anchor, 128 free)."""
        assert self.backbone.decoder_channels is not None
        return int(self.backbone.decoder_channels[-1])
