"""Part-A²-free: the bin coder round-trips every GT box from every one of its foreground points."""

from __future__ import annotations

import math

import pytest
import torch
from model_testkit import CLASSES, car, make_batch, person, surface_frame

from parta2.geometry import points_in_boxes
from parta2.geometry.coders import BinCoder
from parta2.model.config import FreeHeadConfig
from parta2.model.free_head import FreeHead, mean_sizes_for
from parta2.model.point_head import assign_point_targets
from parta2.structures import PointOutputs


def test_bin_coder_round_trips_every_box_from_every_foreground_point():
    boxes = [car(6.0, 2.0, 0.0), car(12.0, -3.0, math.pi / 2 - 1e-3), car(18.0, 4.0, -2.9, l=4.6, w=1.9),
             car(20.0, -6.0, math.pi - 1e-4), person(9.0, -1.0, 1.0), [15.0, 1.0, -0.86, 1.76, 0.6, 1.73, -1.2]]
    labels = [1, 1, 1, 1, 2, 3]
    batch = make_batch([surface_frame(boxes, labels, ground=500)], training=True)
    t = assign_point_targets(batch.voxel_centers, batch.voxel_coords[:, 0], batch.gt_boxes, batch.gt_labels,
                             (0.2, 0.2, 0.2))
    fg = t.foreground
    per_box = torch.bincount(points_in_boxes(batch.voxel_centers[fg], torch.tensor(boxes)), minlength=len(boxes))
    assert bool((per_box > 10).all()), per_box  # every box has foreground points

    cfg = FreeHeadConfig()
    coder = BinCoder(cfg.loc_scope, cfg.loc_bin_size, cfg.num_heading_bins)
    sizes = torch.tensor(mean_sizes_for(cfg, CLASSES))[t.labels[fg] - 1]
    pts, gt = batch.voxel_centers[fg].double(), t.gt_boxes[fg].double()
    bt = coder.encode(pts, gt, sizes.double())
    assert bool(bt.in_range.all())
    dec = coder.decode(pts, coder.targets_to_predictions(bt), sizes.double())
    assert torch.allclose(dec[:, :6], gt[:, :6], atol=1e-6)
    dh = torch.remainder(dec[:, 6] - gt[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert float(dh.abs().max()) < 1e-6


def test_free_head_decode_uses_predicted_class_and_loss_is_zero_without_foreground():
    cfg = FreeHeadConfig()
    head = FreeHead(128, CLASSES, cfg)
    p = 5
    feats = torch.randn(p, 128, requires_grad=True)
    seg = torch.full((p, 3), -5.0)
    seg[:, 1] = 3.0  # every point says "Pedestrian"
    pts = PointOutputs(batch_idx=torch.zeros(p, dtype=torch.int64), coords=torch.randn(p, 3), features=feats,
                       seg_logits=seg, part_logits=torch.zeros(p, 3), seg_scores=torch.sigmoid(seg).max(1).values,
                       part_locs=torch.full((p, 3), 0.5))
    head.eval()
    preds = head(feats)
    assert preds.shape == (p, head.coder.num_channels)
    boxes, scores, labels = head.decode(torch.zeros_like(preds), pts)
    assert labels.tolist() == [2] * p
    assert torch.allclose(boxes[:, 3:6], torch.tensor([0.8, 0.6, 1.73]).expand(p, 3))
    assert torch.allclose(scores, torch.sigmoid(torch.tensor(3.0)).expand(p))
    from parta2.model.point_head import PointTargets

    t = PointTargets(labels=torch.zeros(p, dtype=torch.int64), gt_boxes=torch.zeros(p, 7),
                     part_targets=torch.zeros(p, 3))
    loss = head.loss(preds, pts, t)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert feats.grad is not None and float(feats.grad.abs().sum()) == 0.0


def test_free_proposals_come_only_from_predicted_foreground_points():
    """Paper §3.1.3: a proposal from "each point that is predicted as foreground". A free
    candidate's score is its point's segmentation probability, so the free variant's proposal
    layer keeps scores >= 0.5 by default; the anchor variant keeps every anchor."""
    from parta2.model.config import ModelConfig
    from parta2.model.proposal_layer import ProposalLayer

    free = ModelConfig(variant="free")
    assert free.proposal.train.score_threshold == free.proposal.test.score_threshold == 0.5
    assert ModelConfig(variant="anchor").proposal.test.score_threshold == 0.0
    boxes = torch.tensor([[5.0 + 5 * i, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0] for i in range(4)])
    scores = torch.tensor([0.9, 0.4, 0.6, 0.2])
    layer = ProposalLayer(free.proposal).eval()
    props = layer(boxes, scores, torch.ones(4, dtype=torch.int64), torch.zeros(4, dtype=torch.int64), 1)
    kept = props.roi_scores[0][props.roi_labels[0] > 0]
    assert kept.tolist() == [pytest.approx(0.9), pytest.approx(0.6)]


def test_points_beyond_the_search_range_train_no_centre_bin_but_heading_and_size():
    """A 10 m truck: its far points are > S = 3 m from the centre along x, so their clamped
    x bin / residual would teach the border bin; only their heading, z and size terms count."""
    cfg = FreeHeadConfig()
    head = FreeHead(128, CLASSES, cfg)
    truck = torch.tensor([20.0, 1.0, -0.2, 10.0, 2.5, 3.5, 0.0])
    xs = torch.linspace(15.2, 24.8, 25)
    p = len(xs)
    coords = torch.stack([xs, torch.full((p,), 1.3), torch.full((p,), -0.5)], dim=1)
    pts = PointOutputs(batch_idx=torch.zeros(p, dtype=torch.int64), coords=coords,
                       features=torch.zeros(p, 128), seg_logits=torch.zeros(p, 3),
                       part_logits=torch.zeros(p, 3), seg_scores=torch.ones(p),
                       part_locs=torch.full((p, 3), 0.5))
    from parta2.model.point_head import PointTargets

    t = PointTargets(labels=torch.ones(p, dtype=torch.int64), gt_boxes=truck.expand(p, 7).clone(),
                     part_targets=torch.full((p, 3), 0.5))
    preds = torch.randn(p, head.coder.num_channels, generator=torch.Generator().manual_seed(0),
                        requires_grad=True)
    head.loss(preds, pts, t).backward()
    g = head.coder.split(preds.grad)
    far = (coords[:, 0] - truck[0]).abs() > head.coder.search_range
    assert 0 < int(far.sum()) < p
    x_grad = g.x_logits.abs().sum(1) + g.x_res.abs().sum(1) + g.y_logits.abs().sum(1)
    assert bool((x_grad[far] == 0).all()) and bool((x_grad[~far] > 0).all())
    for part in (g.heading_logits.abs().sum(1), g.size_res.abs().sum(1), g.z_res.abs()):
        assert bool((part > 0).all())  # every foreground point still trains heading, size, z
