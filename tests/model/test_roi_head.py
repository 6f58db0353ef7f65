"""Stage II in the detector: train/eval outputs, edge cases, pooling, post-processing, ablations."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_testkit import CLASSES, CONFIGS, TINY_RANGE, car, make_batch, person, surface_frame

from parta2.config import from_dict, load_yaml
from parta2.geometry import iou_bev, part_location_targets
from parta2.model.builder import build_model
from parta2.model.config import ModelConfig, RoIHeadConfig
from parta2.model.roi_coder import to_canonical
from parta2.model.roi_head import FCAggregation, RoIHead, SparseAggregation, pool_rois, postprocess
from parta2.ops import roi_point_pairs
from parta2.structures import Detections, Losses, PointOutputs

TINY_BOXES = [car(5.0, 1.5, 0.3), person(9.0, -2.0, 1.0)]
ROI_TERMS = {"roi_score", "roi_box", "roi_corner"}
STAGE_ONE_TERMS = {"anchor": {"seg", "part", "rpn_cls", "rpn_box", "rpn_dir"},
                   "free": {"seg", "part", "point_box"}}
#: keeps the tests CPU-sized: fewer sampled RoIs and (except where the paper's stage II
#: is checked) one narrow shared FC instead of 512 x 3
FAST_ROI = {"roi_per_image": 32, "shared_fc": [64]}


def full_config(variant: str, roi: dict | None = None, paper_fc: bool = False,
                **overrides) -> ModelConfig:
    """The small synthetic config's model section, both stages, with overrides."""
    raw = load_yaml(CONFIGS / f"parta2_{variant}_synth_small.yaml")["model"]
    raw.update(overrides)
    fast = {"roi_per_image": FAST_ROI["roi_per_image"]} if paper_fc else FAST_ROI
    raw["roi_head"] = {**raw.get("roi_head", {}), **fast, **(roi or {})}
    return from_dict(ModelConfig, raw)


def tiny_batch(training: bool, boxes=TINY_BOXES, labels=(1, 2), frames: int = 2):
    fr = [surface_frame(boxes, list(labels)[: len(boxes)], seed=i, ground=400, clutter=50,
                        point_cloud_range=TINY_RANGE, frame_id=f"{i:06d}") for i in range(frames)]
    return make_batch(fr, training=training, point_cloud_range=TINY_RANGE)


def train_step(model, batch) -> Losses:
    model.train()
    losses = model(batch)
    losses.total.backward()
    return losses


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_train_and_eval_both_variants(variant):
    torch.manual_seed(0)
    model = build_model(full_config(variant, roi={"score_threshold": 0.0}, paper_fc=True), CLASSES)
    assert isinstance(model.roi_head, RoIHead)
    assert isinstance(model.roi_head.aggregation, SparseAggregation)
    assert model.roi_head.aggregation.out_features == 256 * 7 ** 3
    first = model.roi_head.shared_fc[0].weight
    assert first.shape == (7 ** 3, 256, 512)  # cell-major
    # Xavier-normal with the fans of the (512, 256 * 343) Linear it computes
    assert abs(first.std().item() / math.sqrt(2 / (256 * 343 + 512)) - 1) < 0.01
    assert len(model.roi_head.shared_fc) == 3 * 3 + 2  # (Linear, BN, ReLU) x 3 + 2 dropouts
    losses = train_step(model, tiny_batch(training=True))
    assert set(losses.terms()) == STAGE_ONE_TERMS[variant] | ROI_TERMS
    assert all(bool(torch.isfinite(v)) for v in losses.terms().values())
    missing = [n for n, p in model.roi_head.named_parameters() if p.grad is None]
    assert not missing, missing

    model.eval()
    with torch.no_grad():
        dets = model(tiny_batch(training=False))
    assert [d.frame_id for d in dets] == ["000000", "000001"]
    for d in dets:
        assert isinstance(d, Detections) and d.names == CLASSES
        k = len(d)
        assert 0 < k <= 100 and d.boxes.shape == (k, 7) and d.labels.shape == (k,)
        assert bool(((d.labels >= 1) & (d.labels <= 3)).all())
        assert bool((d.scores[1:] <= d.scores[:-1]).all()) and bool((d.scores >= 0).all())
        for c in d.labels.unique():  # class-aware NMS at 0.01
            b = d.boxes[d.labels == c]
            iou = iou_bev(b, b) - torch.eye(b.shape[0])
            assert float(iou.max()) <= 0.01 + 1e-6
        assert d.proposals is not None and d.proposals.shape[1] == 7
        assert d.point_coords is not None and d.point_seg_scores is not None


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_frame_without_gt_gives_zero_refine_loss_and_backprops(variant):
    torch.manual_seed(0)
    model = build_model(full_config(variant), CLASSES)
    batch = tiny_batch(training=True, boxes=[], labels=(), frames=1)
    losses = train_step(model, batch)
    assert float(losses.roi_box.detach()) == 0.0 and float(losses.roi_corner.detach()) == 0.0
    assert float(losses.roi_score.detach()) > 0.0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


def test_zero_proposals_train_and_eval():
    torch.manual_seed(0)
    none = {"train": {"pre_max": 9000, "post_max": 512, "iou_threshold": 0.8, "score_threshold": 2.0},
            "test": {"pre_max": 9000, "post_max": 100, "iou_threshold": 0.7, "score_threshold": 2.0}}
    model = build_model(full_config("anchor", proposal=none), CLASSES)
    losses = train_step(model, tiny_batch(training=True))
    for name in ROI_TERMS:
        assert float(getattr(losses, name).detach()) == 0.0
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters() if p.grad is not None)
    model.eval()
    with torch.no_grad():
        dets = model(tiny_batch(training=False))
    assert all(len(d) == 0 and d.boxes.shape == (0, 7) and d.proposals.shape == (0, 7) for d in dets)


def test_nan_input_gives_no_detections():
    model = build_model(full_config("anchor"), CLASSES).eval()
    batch = tiny_batch(training=False, frames=1)
    batch = dataclasses.replace(batch, voxel_features=torch.full_like(batch.voxel_features, float("nan")))
    with torch.no_grad():
        assert len(model(batch)[0]) == 0


ABLATIONS = {
    "fixed_size_pooling": dict(roi={"fixed_size_pooling": True}),
    "pool_extra_width": dict(roi={"pool_extra_width": [0.8, 0.4, 0.4]}),
    "fc_7": dict(roi={"aggregation": "fc", "pool_size": [7, 7, 7]}),  # Table 4 row 1
    "sparse_7_no_down": dict(roi={"pool_size": [7, 7, 7], "downsample": False}),  # Table 4 row 2
    "pool_6": dict(roi={"pool_size": [6, 6, 6]}),
    "pool_10": dict(roi={"pool_size": [10, 10, 10]}),
    "no_part": dict(use_part_supervision=False),
    "cls_score": dict(roi={"score_type": "cls"}),
    "stage_one_only": dict(stage_one_only=True),
    "fc_no_norm_no_dropout": dict(roi={"fc_norm": False, "dropout": 0.0}),  # the demo's head
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_builds_and_trains_a_step(name):
    torch.manual_seed(0)
    kw = dict(ABLATIONS[name])
    model = build_model(full_config("anchor", roi=kw.pop("roi", None), **kw), CLASSES)
    batch = tiny_batch(training=True, frames=1)
    losses = train_step(model, batch)
    expect = STAGE_ONE_TERMS["anchor"] - ({"part"} if name == "no_part" else set())
    if name == "stage_one_only":
        assert model.roi_head is None
    else:
        expect |= ROI_TERMS
    assert set(losses.terms()) == expect
    assert all(bool(torch.isfinite(v)) for v in losses.terms().values())
    if name == "fc_7":
        assert isinstance(model.roi_head.aggregation, FCAggregation)
        assert model.roi_head.aggregation.out_features == (4 + 16) * 343
    if name == "sparse_7_no_down":
        assert model.roi_head.aggregation.out_features == 256 * 343
    if name == "pool_10":
        assert model.roi_head.aggregation.out_features == 256 * 125
    if name == "fc_no_norm_no_dropout":
        head = model.roi_head
        fcs = [head.shared_fc, head.score_fc, head.box_fc]
        assert not any(isinstance(m, (torch.nn.BatchNorm1d, torch.nn.Dropout))
                       for fc in fcs for m in fc.modules())
        assert all(m.bias is not None for fc in fcs for m in fc.modules()
                   if isinstance(m, torch.nn.Linear))
    model.eval()
    with torch.no_grad():
        assert len(model(tiny_batch(training=False, frames=1))) == 1


def _points(coords, seg, part=None, features=None, batch_idx=None) -> PointOutputs:
    n = coords.shape[0]
    part = torch.rand(n, 3) if part is None else part
    features = torch.randn(n, 16) if features is None else features
    batch_idx = torch.zeros(n, dtype=torch.int64) if batch_idx is None else batch_idx
    return PointOutputs(batch_idx=batch_idx, coords=coords, features=features,
                        seg_logits=seg.unsqueeze(1), part_logits=part, seg_scores=seg, part_locs=part)


def test_pooling_channels_score_mask_and_canonical_coordinates():
    torch.manual_seed(0)
    roi = torch.tensor([[3.0, -1.0, 0.5, 4.0, 2.0, 1.6, 0.7]])
    local = (torch.rand(300, 3) - 0.5) * torch.tensor([4.4, 2.4, 1.8])  # some outside
    c, s = math.cos(0.7), math.sin(0.7)
    xyz = torch.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c,
                       local[:, 2]], 1) + roi[0, :3]
    seg = torch.rand(300)
    pts = _points(xyz, seg)
    cfg = RoIHeadConfig(pool_size=(4, 4, 4))
    batch0 = torch.zeros(1, dtype=torch.int64)
    pairs = roi_point_pairs(roi, xyz, (4, 4, 4))
    cell = pairs.cell  # (M, 3)
    lin = (cell[:, 0] * 4 + cell[:, 1]) * 4 + cell[:, 2]

    def cell_mean(values):  # brute-force per-cell average, (64, C)
        out = torch.zeros(64, values.shape[1])
        for k in range(64):
            sel = pairs.point_index[lin == k]
            if sel.numel():
                out[k] = values[sel].mean(0)
        return out

    pooled = pool_rois(pts, roi, batch0, 1, cfg, pooled_part="part")
    masked = pts.part_locs * (seg >= 0.3).unsqueeze(1)
    expect = cell_mean(torch.cat([masked, seg.unsqueeze(1)], 1))
    assert torch.allclose(pooled.part.reshape(64, 4), expect, atol=1e-5)
    assert pooled.occupied.reshape(64).sum() == torch.unique(lin).numel()

    pooled = pool_rois(pts, roi, batch0, 1, cfg, pooled_part="canonical_xyz")
    canon = to_canonical(xyz, roi.expand(300, 7))
    expect = cell_mean(canon)
    assert torch.allclose(pooled.part.reshape(64, 4)[:, :3], expect, atol=1e-4)


@pytest.mark.parametrize("heading", [0.7, 2.5, -math.pi / 2, math.pi / 2, -2.0])
def test_axis_part_frame_pools_in_each_rois_own_direction(heading):
    """With ``part_frame="axis"`` (part locations that ignore the front) stage II sees, in
    every RoI, what the box frame would have given for that RoI's own heading: two RoIs on
    the same points, facing opposite ways, pool mirrored parts."""
    torch.manual_seed(1)
    roi = torch.tensor([[3.0, -1.0, 0.5, 4.0, 2.0, 1.6, heading]])
    local = (torch.rand(300, 3) - 0.5) * torch.tensor([4.4, 2.4, 1.8])
    c, s = math.cos(heading), math.sin(heading)
    xyz = torch.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c,
                       local[:, 2]], 1) + roi[0, :3]
    seg = torch.rand(300)  # some below part_score_threshold: their parts are left out
    both = torch.cat([roi, roi + torch.tensor([0, 0, 0, 0, 0, 0, math.pi])])
    cfg = RoIHeadConfig(pool_size=(4, 4, 4))
    axis = part_location_targets(xyz, roi.expand(300, 7), clamp=True, frame="axis")
    pooled = pool_rois(_points(xyz, seg, part=axis), both, torch.zeros(2, dtype=torch.int64), 1,
                       cfg, pooled_part="part", part_frame="axis")
    for k in range(2):
        own = part_location_targets(xyz, both[k:k + 1].expand(300, 7), clamp=True)
        expect = pool_rois(_points(xyz, seg, part=own), both[k:k + 1],
                           torch.zeros(1, dtype=torch.int64), 1, cfg, pooled_part="part")
        torch.testing.assert_close(pooled.part[k], expect.part[0], atol=1e-5, rtol=0)
        assert torch.equal(pooled.occupied[k], expect.occupied[0])
    # the box frame pools the given parts as they are: the opposite RoI's grid is the same
    # cells, mirrored in x and y, holding the same values
    plain = pool_rois(_points(xyz, seg, part=axis), both, torch.zeros(2, dtype=torch.int64), 1,
                      cfg, pooled_part="part")
    torch.testing.assert_close(plain.part[0], plain.part[1].flip(0, 1), atol=1e-5, rtol=0)
    assert not torch.allclose(pooled.part[0], pooled.part[1].flip(0, 1), atol=1e-3)


def test_pooling_keeps_frames_apart():
    xyz = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [10.0, 0.0, 0.0]])
    pts = _points(xyz, torch.ones(3), batch_idx=torch.tensor([0, 0, 1]))
    rois = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]] * 2 + [[10.0, 0, 0, 2, 2, 2, 0]])
    pooled = pool_rois(pts, rois, torch.tensor([0, 1, 1]), 2, RoIHeadConfig(pool_size=(2, 2, 2)),
                       pooled_part="part")
    assert pooled.occupied.reshape(3, -1).sum(1).tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="sorted"):
        pool_rois(pts, rois, torch.tensor([1, 0, 1]), 2, RoIHeadConfig(), pooled_part="part")


def test_fixed_size_pooling_uses_the_class_mean_size():
    model = build_model(full_config("anchor", roi={"fixed_size_pooling": True}), CLASSES)
    rois = torch.tensor([[1.0, 2.0, 3.0, 5.0, 2.0, 2.0, 0.4], [4.0, 0, 0, 1, 1, 1, -1.0]])
    boxes = model.roi_head.pool_boxes(rois, torch.tensor([1, 3]))
    expect = torch.tensor([[1.0, 2.0, 3.0, 3.9, 1.6, 1.56, 0.4], [4.0, 0, 0, 1.76, 0.6, 1.73, -1.0]])
    assert torch.allclose(boxes, expect)


def test_pool_extra_width_enlarges_the_pooled_box_not_the_roi():
    model = build_model(full_config("anchor", roi={"pool_extra_width": [0.8, 0.4, 0.2]}), CLASSES)
    rois = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.5, 0.4]])
    boxes = model.roi_head.pool_boxes(rois, torch.tensor([1]))
    assert torch.allclose(boxes, torch.tensor([[1.0, 2.0, 3.0, 4.8, 2.4, 1.7, 0.4]]))
    assert torch.equal(rois, torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.5, 0.4]]))  # untouched
    fixed = build_model(full_config("anchor", roi={"fixed_size_pooling": True,
                                                   "pool_extra_width": [0.8, 0.4, 0.2]}), CLASSES)
    assert torch.allclose(fixed.roi_head.pool_boxes(rois, torch.tensor([1])),
                          torch.tensor([[1.0, 2.0, 3.0, 4.7, 2.0, 1.76, 0.4]]))
    # a point 0.3 m beyond the RoI's front face: outside the RoI, inside the enlarged box
    part = torch.full((2, 3), 0.5)
    pts = PointOutputs(batch_idx=torch.zeros(2, dtype=torch.long),
                       coords=torch.tensor([[-1.0, 0.3, 0.3], [2.3, 0.3, 0.3]]),
                       features=torch.ones(2, 16), seg_logits=torch.zeros(2, 1), part_logits=part,
                       seg_scores=torch.ones(2), part_locs=part)
    roi = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    cfg = RoIHeadConfig(pool_size=(2, 2, 2))
    plain = pool_rois(pts, roi, torch.tensor([0]), 1, cfg, pooled_part="part")
    wide = pool_rois(pts, model.roi_head.pool_boxes(roi, torch.tensor([1])), torch.tensor([0]), 1, cfg,
                     pooled_part="part")
    assert int(plain.occupied.sum()) == 1 and int(wide.occupied.sum()) == 2


def test_postprocess_threshold_class_aware_nms_and_cap():
    box = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    boxes = torch.tensor([box, [0.5, 0, 0, 4, 2, 1.5, 0], [0.5, 0, 0, 4, 2, 1.5, 0],
                          [20.0, 0, 0, 4, 2, 1.5, 0], [40.0, 0, 0, 4, 2, 1.5, 0],
                          [60.0, 0, 0, 4, 2, 1.5, 0]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.05, float("nan"), 0.6])
    labels = torch.tensor([1, 1, 2, 1, 1, 1])
    batch_idx = torch.tensor([0, 0, 0, 0, 0, 1])
    cfg = RoIHeadConfig(score_threshold=0.1)
    dets = postprocess(boxes, scores, labels, batch_idx, 2, cfg, CLASSES, ["a", "b"])
    # box 1 suppressed by box 0 (same class), box 2 survives (other class), 3 below threshold, 4 NaN
    assert dets[0].scores.tolist() == pytest.approx([0.9, 0.7]) and dets[0].labels.tolist() == [1, 2]
    assert len(dets[1]) == 1 and dets[1].frame_id == "b"
    capped = postprocess(boxes, scores, labels, batch_idx, 2, RoIHeadConfig(max_detections=1), CLASSES)
    assert [len(d) for d in capped] == [1, 1]


def test_postprocess_drops_boxes_smaller_than_a_millimetre():
    """An untrained model's 0.1 um-wide box would be written to a result file as width 0."""
    boxes = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0], [10.0, 0, 0, 4, 1e-7, 1.5, 0],
                          [20.0, 0, 0, 4, 1e-3, 1.5, 0], [30.0, 0, 0, 4, 2, -1.0, 0]])
    dets = postprocess(boxes, torch.tensor([0.9, 0.8, 0.7, 0.6]), torch.ones(4, dtype=torch.long),
                       torch.zeros(4, dtype=torch.long), 1, RoIHeadConfig(), CLASSES)
    assert dets[0].boxes[:, 0].tolist() == [0.0, 20.0]


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_the_papers_aggregation_is_g_then_concat(variant):
    """``aggregation: paper`` (§3.4): one SubM conv G lifts the 4 part channels to C, the pooled
    features join as they are, 2C -> 128 -> 128, max-pool to 7^3, 128 channels at 7^3."""
    torch.manual_seed(0)
    cfg = full_config(variant, roi={"aggregation": "paper", "post_pool_channels": [128, 128]})
    model = build_model(cfg, CLASSES)
    agg = model.roi_head.aggregation
    c = cfg.point_feature_channels
    convs = lambda m: [w for n, w in m.named_parameters() if w.dim() == 5]  # noqa: E731
    assert [tuple(w.shape) for w in convs(agg.part)] == [(c, 3, 3, 3, 4)]  # G alone
    assert convs(agg.sem) == []  # Q_sem unchanged
    assert tuple(convs(agg.merge)[0].shape) == (128, 3, 3, 3, 2 * c)
    assert agg.out_features == 128 * 7 ** 3
    losses = train_step(model, tiny_batch(training=True, frames=1))
    assert set(losses.terms()) == STAGE_ONE_TERMS[variant] | ROI_TERMS
    g = convs(agg.part)[0]
    assert g.grad is not None and float(g.grad.abs().sum()) > 0
    merge = convs(agg.merge)[0].grad  # (128, 3, 3, 3, 2C): [G(part) | pooled features]
    assert float(merge[..., :c].abs().sum()) > 0 and float(merge[..., c:].abs().sum()) > 0


def test_the_kitti_configs_use_the_papers_head_and_the_small_ones_name_theirs():
    from parta2.engine.config import load_config

    for variant in ("anchor", "free"):
        rh = load_config(CONFIGS / f"parta2_{variant}_kitti.yaml").model.roi_head
        assert (rh.aggregation, tuple(rh.post_pool_channels)) == ("paper", (128, 128))
        rh = load_config(CONFIGS / f"parta2_{variant}_synth_small.yaml").model.roi_head
        assert (rh.aggregation, tuple(rh.post_pool_channels)) == ("sparse_conv", (128, 256))
