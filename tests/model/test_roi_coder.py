"""Canonical transformation, stage-II residual coding and the corner loss."""

from __future__ import annotations

import math

import pytest
import torch

from parta2.geometry import boxes_to_corners, iou_3d_aligned, limit_period
from parta2.model.config import RoIHeadConfig
from parta2.model.roi_coder import (
    boxes_from_canonical,
    boxes_to_canonical,
    decode_canonical,
    decode_refinement,
    encode_refinement,
    from_canonical,
    to_canonical,
)
from parta2.model.roi_losses import box_corners, corner_loss, roi_losses
from parta2.model.roi_sampler import RoITargets


def _random_boxes(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 40
    size = 0.5 + 4 * torch.rand(n, 3, generator=g, dtype=dtype)
    heading = (torch.rand(n, 1, generator=g, dtype=dtype) - 0.5) * 4 * math.pi
    return torch.cat([centre, size, heading], dim=1)


def _near(gt: torch.Tensor, seed: int, heading_noise: float = 0.3) -> torch.Tensor:
    """RoIs around GT boxes: centre +-0.5 m, sizes x [0.8, 1.2], heading +- noise."""
    g = torch.Generator().manual_seed(seed)
    rois = gt.clone()
    rois[:, :3] += (torch.rand(gt.shape[0], 3, generator=g, dtype=gt.dtype) - 0.5)
    rois[:, 3:6] *= 0.8 + 0.4 * torch.rand(gt.shape[0], 3, generator=g, dtype=gt.dtype)
    rois[:, 6] += (torch.rand(gt.shape[0], generator=g, dtype=gt.dtype) - 0.5) * 2 * heading_noise
    return rois


def test_canonical_frame_by_hand():
    roi = torch.tensor([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2]])
    # 1 m along +y in LiDAR = 1 m ahead along the heading; 1 m along -x = 1 m to the left
    pts = torch.tensor([[1.0, 3.0, -1.0], [0.0, 2.0, 0.5]])
    canon = to_canonical(pts, roi.expand(2, 7))
    assert torch.allclose(canon, torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 1.5]]), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_canonical_round_trip_points_and_boxes(seed):
    rois = _random_boxes(50, seed)
    pts = (torch.rand(50, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
           - 0.5) * 60
    assert torch.allclose(from_canonical(to_canonical(pts, rois), rois), pts, atol=1e-10)
    boxes = _random_boxes(50, seed + 10)
    assert torch.allclose(boxes_from_canonical(boxes_to_canonical(boxes, rois), rois), boxes,
                          atol=1e-10)
    # the canonical transform is rigid: corners map to corners
    canon = boxes_to_canonical(boxes, rois)
    c_lidar = boxes_to_corners(boxes).reshape(-1, 3)
    c_canon = boxes_to_corners(canon).reshape(-1, 3)
    assert torch.allclose(to_canonical(c_lidar, rois.repeat_interleave(8, 0)), c_canon, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_encode_decode_round_trip(seed):
    gt = _random_boxes(200, seed)
    rois = _near(gt, seed, heading_noise=math.pi)  # any relative heading, flip included
    deltas = encode_refinement(gt, rois)
    assert deltas.shape == (200, 7)
    assert bool((deltas[:, 6] >= -math.pi / 2).all() and (deltas[:, 6] < math.pi / 2).all())
    back = decode_refinement(deltas, rois)
    assert torch.allclose(back[:, :6], gt[:, :6], atol=1e-9)
    # heading equal up to the flip (the same cuboid): difference is a multiple of pi
    d = limit_period(back[:, 6] - gt[:, 6], 0.5, math.pi)
    assert torch.allclose(d, torch.zeros_like(d), atol=1e-9)
    assert torch.allclose(iou_3d_aligned(back, gt), torch.ones(200, dtype=gt.dtype), atol=1e-6)
    assert bool((back[:, 6] >= -math.pi).all() and (back[:, 6] < math.pi).all())


def test_refinement_targets_by_hand():
    roi = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2]])
    assert torch.allclose(encode_refinement(roi, roi), torch.zeros(1, 7), atol=1e-6)
    # GT 1 m ahead of the RoI (along its heading = +y), turned by pi - 0.1 -> flipped to -0.1
    gt = torch.tensor([[10.0, 6.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2 + math.pi - 0.1]])
    d = encode_refinement(gt, roi)[0]
    assert torch.allclose(d[0], torch.tensor(1.0 / math.sqrt(20.0)), atol=1e-6)  # dx / diag
    assert abs(float(d[1])) < 1e-6 and abs(float(d[6]) + 0.1) < 1e-6
    # decoding in the canonical frame puts the box ahead on X'
    canon = decode_canonical(d.unsqueeze(0), roi)
    assert torch.allclose(canon[0, :3], torch.tensor([1.0, 0.0, 0.0]), atol=1e-6)


def test_corner_loss_ignores_the_flip_and_grows_with_error():
    gt = _random_boxes(10, 3, torch.float32)
    assert torch.allclose(box_corners(gt), boxes_to_corners(gt), atol=1e-5)
    flipped = gt.clone()
    flipped[:, 6] += math.pi
    assert float(corner_loss(gt, gt).abs().max()) < 1e-6
    assert float(corner_loss(flipped, gt).abs().max()) < 1e-5
    shifted = gt.clone()  # along z: the flipped GT's corners are never nearer
    shifted[:, 2] += 0.5
    more = gt.clone()
    more[:, 2] += 2.0
    small, big = corner_loss(shifted, gt), corner_loss(more, gt)
    assert torch.allclose(small, torch.full_like(small, 0.125), atol=1e-5)  # 0.5 * 0.5^2 / 1
    assert torch.allclose(big, torch.full_like(big, 1.5), atol=1e-5)  # 2 - 0.5


def _targets(rois, gt, fg, iou):
    n = rois.shape[0]
    return RoITargets(rois=rois, roi_labels=torch.ones(n, dtype=torch.int64),
                      roi_scores=torch.ones(n), batch_idx=torch.zeros(n, dtype=torch.int64),
                      gt_boxes=gt, iou=iou, fg=fg, score_labels=iou.clamp(0, 1))


def test_losses_zero_at_the_target_and_no_foreground_backprops():
    gt = _random_boxes(6, 4, torch.float32)
    rois = _near(gt, 4)
    cfg = RoIHeadConfig()
    fg = torch.tensor([True, True, True, False, False, False])
    t = _targets(rois, torch.where(fg.unsqueeze(1), gt, rois), fg, torch.full((6,), 0.8))
    perfect = encode_refinement(gt, rois)
    perfect[~fg] = 0.0
    deltas = perfect.clone().requires_grad_(True)
    _, l_box, l_corner = roi_losses(torch.zeros(6, requires_grad=True), deltas, t, cfg)
    assert float(l_box.detach()) < 1e-8 and float(l_corner.detach()) < 1e-8
    # no foreground: exact zeros that still back-propagate; a wild background residual is harmless
    wild = torch.full((6, 7), 80.0, requires_grad=True)
    none = _targets(rois, rois, torch.zeros(6, dtype=torch.bool), torch.zeros(6))
    logits = torch.zeros(6, requires_grad=True)
    l_score, l_box, l_corner = roi_losses(logits, wild, none, cfg)
    assert float(l_box.detach()) == 0.0 and float(l_corner.detach()) == 0.0
    assert abs(float(l_score.detach()) - math.log(2.0)) < 1e-6
    (l_score + l_box + l_corner).backward()
    assert torch.isfinite(wild.grad).all() and float(wild.grad.abs().sum()) == 0.0
    assert torch.isfinite(logits.grad).all()


def test_box_loss_normalised_by_foreground_count():
    gt = _random_boxes(4, 5, torch.float32)
    rois = _near(gt, 5)
    cfg = RoIHeadConfig()
    deltas = encode_refinement(gt, rois) + 1.0  # every residual off by 1: 7 * (1 - beta/2)
    one = torch.tensor([True, False, False, False])
    two = torch.tensor([True, True, False, False])
    for fg in (one, two):
        t = _targets(rois, torch.where(fg.unsqueeze(1), gt, rois), fg, torch.full((4,), 0.6))
        _, l_box, _ = roi_losses(torch.zeros(4), deltas, t, cfg)
        assert abs(float(l_box) - 7 * (1 - cfg.smooth_l1_beta / 2)) < 1e-4


def test_losses_of_half_precision_outputs_use_full_precision_targets():
    """Under autocast the head's outputs are half precision; the targets (differences of
    absolute coordinates, here 60-70 m out) must not be: the loss of bf16 residuals equals
    the loss of the same values in float32, and the perfect residuals still give ~0."""
    gt = _random_boxes(6, 5, torch.float64)
    gt[:, 0] += 60.0
    rois = _near(gt, 6)
    fg = torch.ones(6, dtype=torch.bool)
    t = _targets(rois.float(), gt.float(), fg, torch.full((6,), 0.8))
    cfg = RoIHeadConfig()
    deltas = (encode_refinement(gt, rois) + 0.01).to(torch.bfloat16)
    half = roi_losses(torch.zeros(6, dtype=torch.bfloat16), deltas, t, cfg)
    full = roi_losses(torch.zeros(6), deltas.float(), t, cfg)
    for a, b in zip(half[::-1], full[::-1], strict=True):  # corner, box, score
        torch.testing.assert_close(a.float(), b)
        assert a.dtype == torch.float32
