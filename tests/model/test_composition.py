"""PartA2 as parts: the builder's choice per variant, class sizes handed to stage II, and a
stand-in proposal head plugged in through the ProposalHead interface."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from model_testkit import CLASSES, CONFIGS, TINY_RANGE, car, make_batch, person, surface_frame
from torch import nn

import parta2.model.builder as builder
import parta2.model.roi_head as roi_head_module
from parta2.config import from_dict, load_yaml
from parta2.model.anchor_head import AnchorProposalHead
from parta2.model.backbone import SparseUNet
from parta2.model.builder import build_model
from parta2.model.config import ModelConfig
from parta2.model.free_head import FreeProposalHead
from parta2.model.parta2 import PartA2
from parta2.model.point_head import PointHead
from parta2.model.proposal_head import Candidates, ProposalHead
from parta2.model.proposal_layer import ProposalLayer
from parta2.model.roi_head import RoIHead, build_roi_head
from parta2.structures import Detections, Losses

#: the checkpoint layout: top-level modules in registration order
CHILDREN = {"anchor": ["backbone", "point_head", "bev", "rpn", "anchor_head", "proposal_layer",
                       "roi_head"],
            "free": ["backbone", "point_head", "free_head", "proposal_layer", "roi_head"]}
HEADS = {"anchor": AnchorProposalHead, "free": FreeProposalHead}


def config(variant: str, stage_one_only: bool = False) -> ModelConfig:
    """The small synthetic config's model section with a CPU-sized stage II."""
    raw = load_yaml(CONFIGS / f"parta2_{variant}_synth_small.yaml")["model"]
    raw["stage_one_only"] = stage_one_only
    raw["roi_head"] = {**raw.get("roi_head", {}), "roi_per_image": 32, "shared_fc": [64]}
    return from_dict(ModelConfig, raw)


def tiny_batch(training: bool, frames: int = 2):
    fr = [surface_frame([car(5.0, 1.5, 0.3), person(9.0, -2.0, 1.0)], [1, 2], seed=i, ground=400,
                        clutter=50, point_cloud_range=TINY_RANGE, frame_id=f"{i:06d}")
          for i in range(frames)]
    return make_batch(fr, training=training, point_cloud_range=TINY_RANGE)


@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_each_variant_is_built_from_its_parts(variant):
    model = build_model(config(variant), CLASSES)
    head = model.proposal_head
    assert type(head) is HEADS[variant]
    assert isinstance(model.backbone, SparseUNet) and isinstance(model.point_head, PointHead)
    assert isinstance(model.roi_head, RoIHead)
    assert [name for name, _ in model.named_children()] == CHILDREN[variant]
    for name, part in head.named_children():  # the head's parts are the model's, not copies
        assert getattr(model, name) is part
    model.eval()
    assert not head.training and not model.proposal_layer.training
    model.train()
    assert head.training and model.proposal_layer.training
    assert build_model(config(variant, stage_one_only=True), CLASSES).roi_head is None


@pytest.mark.parametrize("variant, expect", [
    ("anchor", [(1.76, 0.6, 1.73), (3.9, 1.6, 1.56)]),  # the anchor sizes
    ("free", [(1.76, 0.6, 1.73), (3.9, 1.6, 1.56)]),  # free_head.mean_sizes
])
def test_roi_head_gets_the_class_sizes_from_the_builder(variant, expect, monkeypatch):
    cfg = config(variant)
    classes = ["Cyclist", "Car"]  # class order, not config order
    assert builder.class_sizes(cfg, classes) == expect
    model = build_model(cfg, classes)
    torch.testing.assert_close(model.roi_head.class_sizes, torch.tensor(expect))
    monkeypatch.setattr(builder, "class_sizes", lambda cfg, names: [(1.0, 2.0, 3.0)] * len(names))
    model = build_model(cfg, classes)
    torch.testing.assert_close(model.roi_head.class_sizes, torch.tensor([(1.0, 2.0, 3.0)] * 2))


def test_roi_head_does_not_import_stage_one_heads():
    tree = ast.parse(Path(roi_head_module.__file__).read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    forbidden = {"parta2.model.anchor_head", "parta2.model.free_head", "parta2.model.builder"}
    assert not names & forbidden, sorted(names & forbidden)


class PointBoxHead(ProposalHead):
    """Stand-in: one axis-aligned box per point from a linear layer, scored by the seg head."""

    def __init__(self, channels: int, proposal_layer: ProposalLayer):
        super().__init__()
        self.box = nn.Linear(channels, 7)
        self.proposal_layer = proposal_layer
        self.modes: list[bool] = []

    def forward(self, unet, points, batch):
        self.modes.append(self.training)
        return self.box(points.features)  # (P, 7)

    def loss(self, preds, points, targets, batch):
        return Losses(point_box=preds.square().mean())

    @torch.no_grad()
    def propose(self, preds, points, batch):
        boxes = torch.cat([points.coords + preds[:, :3], preds[:, 3:6].clamp(-2, 2).exp(),
                           torch.zeros_like(preds[:, :1])], dim=1)
        cand = Candidates(boxes, points.seg_scores, torch.ones_like(points.batch_idx),
                          points.batch_idx)
        return cand, self.proposal_layer(cand.boxes, cand.scores, cand.labels, cand.batch_idx,
                                         batch.batch_size)


@pytest.mark.parametrize("with_roi_head", [False, True])
def test_a_custom_proposal_head_plugs_in(with_roi_head):
    torch.manual_seed(0)
    cfg = config("anchor")
    backbone = SparseUNet(cfg.backbone)
    point_head = PointHead(backbone.out_channels, len(CLASSES), cfg.point_head)
    head = PointBoxHead(backbone.out_channels, ProposalLayer(cfg.proposal))
    roi_head = build_roi_head(cfg, CLASSES, [(1.0, 1.0, 1.0)] * 3) if with_roi_head else None
    model = PartA2(cfg, CLASSES, backbone, point_head, head, roi_head)
    assert model.proposal_head is head and model.box is head.box
    assert [n for n, _ in model.named_children()] == (
        ["backbone", "point_head", "box", "proposal_layer"] + ["roi_head"] * with_roi_head)
    own = [id(p) for m in (backbone, point_head, head) + ((roi_head,) if roi_head else ())
           for p in m.parameters()]
    assert [id(p) for p in model.parameters()] == own
    assert {"box.weight", "box.bias"} <= set(model.state_dict())

    model.train()
    batch = tiny_batch(training=True)
    losses = model(batch)
    roi_terms = {"roi_score", "roi_box", "roi_corner"} if with_roi_head else set()
    assert set(losses.terms()) == {"seg", "part", "point_box"} | roi_terms
    losses.total.backward()
    assert head.box.weight.grad is not None and bool(head.box.weight.grad.abs().sum() > 0)
    s1 = model.forward_stage_one(batch, need_proposals=True)
    assert s1.boxes.shape == (batch.voxel_coords.shape[0], 7)
    assert s1.proposals.rois.shape == (2, cfg.proposal.train.post_max, 7)

    model.eval()
    with torch.no_grad():
        dets = model(tiny_batch(training=False))
    assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
    assert all(d.proposals.shape[0] <= cfg.proposal.test.post_max for d in dets)
    assert head.modes == [True, True, False]  # the unregistered head follows train()/eval()


def test_a_proposal_head_must_keep_its_state_in_parts():
    cfg = config("anchor", stage_one_only=True)
    backbone = SparseUNet(cfg.backbone)
    point_head = PointHead(backbone.out_channels, len(CLASSES), cfg.point_head)

    class OwnWeight(PointBoxHead):
        def __init__(self):
            super().__init__(backbone.out_channels, ProposalLayer(cfg.proposal))
            self.scale = nn.Parameter(torch.ones(1))

    class Clash(PointBoxHead):
        def __init__(self):
            super().__init__(backbone.out_channels, ProposalLayer(cfg.proposal))
            self.backbone = nn.Linear(1, 1)

    with pytest.raises(ValueError, match="submodules"):
        PartA2(cfg, CLASSES, backbone, point_head, OwnWeight())
    with pytest.raises(ValueError, match="'backbone' clashes"):
        PartA2(cfg, CLASSES, backbone, point_head, Clash())
    with pytest.raises(TypeError):
        type("Incomplete", (ProposalHead,), {"forward": lambda self, *a: None})()
