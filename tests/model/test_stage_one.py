"""PartA2 stage I, both variants: output shapes, loss terms, edge cases (no GT, NaN input)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from model_testkit import CLASSES, TINY_RANGE, car, make_batch, model_config, person, surface_frame

from parta2.model.builder import build_model
from parta2.structures import Detections, Losses

TINY_BOXES = [car(5.0, 1.5, 0.3), person(9.0, -2.0, 1.0)]


def tiny_batch(training: bool, boxes=TINY_BOXES, labels=(1, 2), frames: int = 2):
    fr = [surface_frame(boxes, list(labels)[: len(boxes)], seed=i, ground=400, clutter=50,
                        point_cloud_range=TINY_RANGE, frame_id=f"{i:06d}") for i in range(frames)]
    return make_batch(fr, training=training, point_cloud_range=TINY_RANGE)


STAGE_ONE_TERMS = {"anchor": {"seg", "part", "rpn_cls", "rpn_box", "rpn_dir"},
                   "free": {"seg", "part", "point_box"}}


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_shapes_and_losses(variant):
    torch.manual_seed(0)
    model = build_model(model_config(variant), CLASSES)
    batch = tiny_batch(training=True)
    model.train()
    losses = model(batch)
    assert isinstance(losses, Losses)
    assert set(losses.terms()) == STAGE_ONE_TERMS[variant]
    assert all(bool(torch.isfinite(v)) for v in losses.terms().values())
    losses.total.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)

    s1 = model.forward_stage_one(batch, need_proposals=True)  # training mode: train NMS settings
    v = batch.voxel_coords.shape[0]
    c = 16 if variant == "anchor" else 128
    pts = s1.points
    assert pts.features.shape == (v, c)
    assert pts.coords.shape == (v, 3) and torch.equal(pts.coords, batch.voxel_centers)
    assert pts.seg_logits.shape == (v, 1 if variant == "anchor" else 3)
    assert pts.part_logits.shape == (v, 3) and pts.part_locs.shape == (v, 3)
    assert pts.seg_scores.shape == (v,)
    n_cand = 16 * 16 * 6 * 2 if variant == "anchor" else v  # BEV 16x16, 3 classes x 2 rotations
    assert s1.boxes.shape == (n_cand, 7) and s1.scores.shape == (n_cand,)
    assert s1.proposals.rois.shape == (2, 512, 7)
    assert not s1.proposals.rois.requires_grad

    model.eval()
    with torch.no_grad():
        dets = model(tiny_batch(training=False))
    assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
    for d in dets:
        k = len(d)
        assert d.boxes.shape == (k, 7) and d.scores.shape == (k,) and d.labels.shape == (k,)
        assert d.proposals.shape[1] == 7 and d.proposals.shape[0] <= 100
        assert d.point_coords.shape[1] == 3 and d.point_part_locs.shape[1] == 3
    assert [d.frame_id for d in dets] == ["000000", "000001"]


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_frame_without_gt_gives_zero_box_loss_and_backprops(variant):
    torch.manual_seed(0)
    model = build_model(model_config(variant), CLASSES).train()
    batch = tiny_batch(training=True, boxes=[], labels=(), frames=1)
    assert int((batch.gt_labels > 0).sum()) == 0
    losses = model(batch)
    box_terms = ["rpn_box", "rpn_dir"] if variant == "anchor" else ["point_box"]
    for name in box_terms + ["part"]:
        assert float(getattr(losses, name).detach()) == 0.0, name
    assert float(losses.seg.detach()) > 0
    losses.total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_nan_input_gives_no_detections(variant):
    model = build_model(model_config(variant), CLASSES).eval()
    batch = tiny_batch(training=False, frames=1)
    batch = dataclasses.replace(batch, voxel_features=torch.full_like(batch.voxel_features, float("nan")))
    with torch.no_grad():
        dets = model(batch)
    assert len(dets[0]) == 0 and dets[0].proposals.shape == (0, 7)


def test_without_part_supervision_has_no_part_branch():
    model = build_model(model_config("anchor", use_part_supervision=False), CLASSES).train()
    losses = model(tiny_batch(training=True, frames=1))
    assert losses.part is None and losses.seg is not None
    s1 = model.forward_stage_one(tiny_batch(training=True, frames=1))
    assert s1.points.part_logits.shape[1] == 0


def test_point_features_follow_the_input_voxel_order():
    torch.manual_seed(0)
    model = build_model(model_config("free"), CLASSES).eval()
    batch = tiny_batch(training=False, frames=1)
    perm = torch.randperm(batch.voxel_coords.shape[0])
    shuffled = dataclasses.replace(batch, voxel_features=batch.voxel_features[perm],
                                   voxel_coords=batch.voxel_coords[perm], voxel_centers=batch.voxel_centers[perm],
                                   voxel_num_points=batch.voxel_num_points[perm])
    with torch.no_grad():
        a = model.backbone(batch.voxel_features, batch.voxel_coords, batch.spatial_shape, 1).point_features
        b = model.backbone(shuffled.voxel_features, shuffled.voxel_coords, batch.spatial_shape, 1).point_features
    assert torch.allclose(a[perm], b, atol=1e-4)


def test_bev_height_mismatch_is_a_clear_error():
    model = build_model(model_config("anchor"), CLASSES).eval()
    batch = tiny_batch(training=False, frames=1)
    keep = batch.voxel_coords[:, 1] < 20  # a 20-voxel z grid: BEV height 1, not 2
    batch = dataclasses.replace(batch, spatial_shape=(20, *batch.spatial_shape[1:]),
                                voxel_coords=batch.voxel_coords[keep], voxel_features=batch.voxel_features[keep],
                                voxel_centers=batch.voxel_centers[keep], voxel_num_points=batch.voxel_num_points[keep])
    with pytest.raises(ValueError, match="BEV map has height"):
        model(batch)


@pytest.mark.parametrize("channels_last", [False, True])
def test_anchor_head_one_gemm_equals_three_convs(channels_last):
    from parta2.model.anchor_head import AnchorHead

    torch.manual_seed(0)
    cfg = model_config("anchor")
    head = AnchorHead(32, CLASSES, cfg.anchor_head)
    for m in (head.conv_cls, head.conv_box, head.conv_dir):
        torch.nn.init.normal_(m.bias)
    x = torch.randn(2, 32, 5, 7, dtype=torch.float64)
    head = head.double()
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    got = head(x)
    b = x.shape[0]

    def ref(conv, per):
        return conv(x).permute(0, 2, 3, 1).reshape(b, -1, per)

    torch.testing.assert_close(got.cls_logits, ref(head.conv_cls, len(CLASSES)))
    torch.testing.assert_close(got.box_deltas, ref(head.conv_box, 7))
    torch.testing.assert_close(got.dir_logits, ref(head.conv_dir, 2))


def test_anchors_of_a_half_precision_map_stay_full_precision():
    """Under autocast the RPN map is half precision; the anchors (centres up to 70 m, which
    float16 rounds by centimetres) and so the training targets must not follow it."""
    from parta2.model.anchor_head import AnchorHead

    head = AnchorHead(32, CLASSES, model_config("anchor").anchor_head)
    pcr = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    got = {dt: head.anchors(torch.zeros(1, 32, 4, 6, dtype=dt), pcr).boxes
           for dt in (torch.float16, torch.bfloat16, torch.float32, torch.float64)}
    assert got[torch.float16].dtype == got[torch.bfloat16].dtype == torch.float32
    assert got[torch.float64].dtype == torch.float64
    torch.testing.assert_close(got[torch.float16], got[torch.float32], rtol=0, atol=0)


def test_rpn_checkpointing_gives_the_same_outputs_and_gradients():
    from parta2.model.backbone import RPNBackbone2D
    from parta2.model.config import RPNConfig

    torch.manual_seed(0)
    small = dict(layer_nums=(1, 1), num_filters=(8, 16), num_upsample_filters=(8, 8))
    plain = RPNBackbone2D(6, RPNConfig(**small)).double().train()
    ckpt = RPNBackbone2D(6, RPNConfig(**small, checkpoint=True)).double().train()
    ckpt.load_state_dict(plain.state_dict())
    x = torch.randn(2, 6, 8, 10, dtype=torch.float64)
    outs = []
    for model in (plain, ckpt):
        xi = x.clone().requires_grad_(True)
        out = model(xi)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        outs.append((out.detach(), xi.grad, [p.grad for p in model.parameters()]))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1])
    for a, b in zip(outs[0][2], outs[1][2]):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rpn_output_keeps_the_input_dtype(dtype, bf16):
    """The RPN hands back its input's dtype (a float64 model stays float64 end to end; the
    CPU bf16 autocast is internal)."""
    from parta2.model.backbone import RPNBackbone2D
    from parta2.model.config import RPNConfig

    small = dict(layer_nums=(1, 1), num_filters=(8, 16), num_upsample_filters=(8, 8))
    rpn = RPNBackbone2D(6, RPNConfig(**small, bf16_autocast=bf16)).to(dtype).eval()
    out = rpn(torch.randn(1, 6, 8, 10, dtype=dtype))
    assert out.dtype == dtype and out.shape == (1, 16, 8, 10)
