"""Residual / bin coders and part-location targets: round trips and hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from parta2.geometry import (
    BinCoder,
    ResidualCoder,
    add_sin_difference,
    axis_flipped,
    direction_targets,
    limit_period,
    part_location_targets,
    points_in_boxes,
)
from parta2.geometry.coders import take_bin
from tests.geometry.conftest import random_boxes


def angle_close(a: torch.Tensor, b: torch.Tensor, tol: float) -> bool:
    return bool((limit_period(a - b).abs() < tol).all())


# --------------------------------------------------------------------------- residual coder


def test_residual_encode_values():
    anchor = torch.tensor([[10.0, 5.0, -1.0, 3.0, 4.0, 2.0, 0.5]])
    gt = torch.tensor([[15.0, 0.0, 1.0, 6.0, 4.0, 1.0, 1.0]])
    d = ResidualCoder().encode(gt, anchor)
    expected = torch.tensor([[1.0, -1.0, 1.0, math.log(2), 0.0, math.log(0.5), 0.5]])
    torch.testing.assert_close(d, expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_residual_round_trip_with_direction_bins(device, dtype):
    rng = np.random.default_rng(0)
    gt = torch.as_tensor(random_boxes(rng, 500, spread=40), dtype=dtype, device=device)
    anchors = gt.clone()
    anchors[:, :3] += torch.randn(500, 3, dtype=dtype, device=device)
    anchors[:, 3:6] = torch.tensor([3.9, 1.6, 1.56], dtype=dtype, device=device)
    anchors[:, 6] = torch.where(torch.rand(500, device=device) < 0.5, 0.0, math.pi / 2).to(dtype)
    coder = ResidualCoder()
    deltas = coder.encode(gt, anchors)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    back = coder.decode(deltas, anchors)
    torch.testing.assert_close(back, gt, atol=tol, rtol=tol)
    # the sin-difference loss cannot tell theta from theta + pi: the direction bin can
    flipped = deltas.clone()
    flipped[:, 6] += math.pi
    dirs = direction_targets(gt[:, 6], anchors[:, 6])
    fixed = coder.decode(flipped, anchors, dir_labels=dirs)
    assert angle_close(fixed[:, 6], gt[:, 6], tol)
    torch.testing.assert_close(fixed[:, :6], gt[:, :6], atol=tol, rtol=tol)
    # batched leading dims
    b2 = coder.decode(deltas.view(5, 100, 7), anchors.view(5, 100, 7))
    torch.testing.assert_close(b2.view(500, 7), back)


def test_direction_targets_bins():
    h = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4 - 1e-3, math.pi / 4 + 1e-3])
    assert direction_targets(h, offset=math.pi / 4).tolist() == [1, 0, 0, 1, 1, 0]
    assert direction_targets(h, offset=0.0).tolist() == [0, 0, 1, 1, 0, 0]
    assert direction_targets(h, offset=0.0, num_bins=4).tolist() == [0, 1, 2, 3, 0, 0]
    with pytest.raises(ValueError, match="anchor_heading"):
        direction_targets(h, torch.zeros(2))


def test_add_sin_difference():
    a = torch.randn(10, 7)
    b = torch.randn(10, 7)
    a2, b2 = add_sin_difference(a, b)
    torch.testing.assert_close(a2[:, :6], a[:, :6])
    torch.testing.assert_close(b2[:, :6], b[:, :6])
    torch.testing.assert_close(a2[:, 6] - b2[:, 6], torch.sin(a[:, 6] - b[:, 6]))


def test_residual_bad_input():
    with pytest.raises(ValueError, match=r"ResidualCoder.encode: argument 'anchors' must be \(...,7\)"):
        ResidualCoder().encode(torch.ones(3, 7), torch.ones(3, 6))


# --------------------------------------------------------------------------- bin coder


def _points_in(boxes: torch.Tensor, per_box: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random points inside each box (in its frame), and their box index."""
    idx = torch.as_tensor(rng.integers(0, len(boxes), per_box * len(boxes)))
    u = torch.as_tensor(rng.uniform(-0.5, 0.5, (len(idx), 3)), dtype=boxes.dtype)
    b = boxes[idx]
    local = u * b[:, 3:6]
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    pts = torch.stack(
        [b[:, 0] + local[:, 0] * c - local[:, 1] * s, b[:, 1] + local[:, 0] * s + local[:, 1] * c, b[:, 2] + local[:, 2]],
        1,
    )
    return pts, idx


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_bin_round_trip_every_foreground_point(dtype):
    rng = np.random.default_rng(1)
    boxes = torch.as_tensor(random_boxes(rng, 40, spread=30), dtype=dtype)
    boxes[:, 3:6] = boxes[:, 3:6].clamp(max=4.0)  # centre within S = 3 m of every inside point
    pts, idx = _points_in(boxes, 30, rng)
    mean = torch.tensor([3.9, 1.6, 1.56], dtype=dtype).expand(len(pts), 3)
    coder = BinCoder()
    t = coder.encode(pts, boxes[idx], mean)
    assert t.in_range.all()
    assert t.bin_x.dtype == torch.int64
    assert t.bin_x.min() >= 0 and t.bin_x.max() < 12 and t.bin_heading.max() < 12
    assert (t.res_x.abs() <= 0.5 + 1e-6).all() and (t.res_heading.abs() <= 1 + 1e-6).all()
    preds = coder.targets_to_predictions(t)
    assert preds.shape == (len(pts), coder.num_channels) == (len(pts), 76)
    dec = coder.decode(pts, preds, mean)
    tol = 2e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(dec[:, :6], boxes[idx, :6], atol=tol, rtol=tol)
    assert angle_close(dec[:, 6], boxes[idx, 6], tol)
    # the split parts pick the GT bin's residual
    p = coder.split(preds)
    torch.testing.assert_close(take_bin(p.x_res, t.bin_x), t.res_x)


def test_bin_values_follow_paper():
    coder = BinCoder(search_range=3.0, bin_size=0.5, num_heading_bins=12)
    pts = torch.tensor([[0.0, 0.0, 0.0]])
    gt = torch.tensor([[0.3, -2.9, 0.7, 4.0, 2.0, 1.0, math.pi / 6 + 0.1]])
    mean = torch.tensor([[2.0, 2.0, 2.0]])
    t = coder.encode(pts, gt, mean)
    assert t.bin_x.item() == 6 and t.bin_y.item() == 0  # floor((0.3+3)/0.5), floor(0.1/0.5)
    assert t.res_x.item() == pytest.approx((3.3 - 3.25) / 0.5)
    assert t.res_y.item() == pytest.approx((0.1 - 0.25) / 0.5)
    assert t.bin_heading.item() == 1  # bin centres at k * 30 deg
    assert t.res_heading.item() == pytest.approx(0.1 / (math.pi / 12), rel=1e-5)
    assert t.res_z.item() == pytest.approx(0.7)
    torch.testing.assert_close(t.res_size, torch.log(torch.tensor([[2.0, 1.0, 0.5]])))
    far = coder.encode(pts, torch.tensor([[5.0, 0, 0, 1, 1, 1, 0]]), mean)
    assert not far.in_range.item() and far.bin_x.item() == 11


def test_bin_bad_input():
    coder = BinCoder()
    with pytest.raises(ValueError, match="gt_boxes"):
        coder.encode(torch.zeros(3, 3), torch.zeros(2, 7), torch.ones(3, 3))
    with pytest.raises(ValueError, match=r"argument 'preds' must be \(N,76\)"):
        coder.decode(torch.zeros(3, 3), torch.zeros(3, 70), torch.ones(3, 3))
    with pytest.raises(ValueError, match="positive integer"):
        BinCoder(search_range=3.0, bin_size=0.7)


# --------------------------------------------------------------------------- part locations


def test_part_location_targets(device):
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]], device=device)
    pts = torch.tensor(
        [[1.0, 2.0, 3.0], [1.0, 4.0, 3.5], [2.0, 2.0, 2.5], [0.0, 0.0, 3.0]], device=device
    )  # centre, front-top, right-bottom, rear-left (heading +y: front is +y, left is -x)
    out = part_location_targets(pts, box.expand(4, 7))
    expected = torch.tensor(
        [[0.5, 0.5, 0.5], [1.0, 0.5, 1.0], [0.5, 0.0, 0.0], [0.0, 1.0, 0.5]], device=device
    )
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)
    rng = np.random.default_rng(3)
    boxes = torch.as_tensor(random_boxes(rng, 20), device=device)
    p, idx = _points_in(boxes.cpu(), 20, rng)
    p, idx = p.to(device), idx.to(device)
    loc = part_location_targets(p, boxes[idx])
    assert (loc >= -1e-9).all() and (loc <= 1 + 1e-9).all()
    # inside points (faces included) <=> part location in [0, 1]^3
    assert (points_in_boxes(p, boxes) >= 0).all()
    far = p + 10
    assert ((part_location_targets(far, boxes[idx]) - 0.5).abs() > 0.5).any(dim=1).all()
    clamped = part_location_targets(far, boxes[idx], clamp=True)
    assert (clamped >= 0).all() and (clamped <= 1).all()


def test_axis_part_frame_ignores_the_front(device):
    """``frame="axis"``: the heading modulo pi -- the same targets for h and h + pi, x and y
    mirrored (``1 -``) against the box frame exactly where ``axis_flipped`` says."""
    rng = np.random.default_rng(5)
    boxes = torch.as_tensor(random_boxes(rng, 30), device=device)
    edge = torch.tensor([math.pi / 2, -math.pi / 2, math.pi, -math.pi, 0.0], dtype=boxes.dtype,
                        device=device)
    boxes[:5, 6] = edge  # the fold's boundaries by hand
    p, idx = _points_in(boxes.cpu(), 30, rng)
    p, idx = p.to(device), idx.to(device)
    b = boxes[idx]
    box_frame = part_location_targets(p, b)
    axis = part_location_targets(p, b, frame="axis")
    turned = b.clone()
    turned[:, 6] += math.pi
    torch.testing.assert_close(part_location_targets(p, turned, frame="axis"), axis,
                               atol=1e-9, rtol=0)
    flip = axis_flipped(b[:, 6])
    mirrored = torch.where(flip[:, None], 1 - box_frame[:, :2], box_frame[:, :2])
    torch.testing.assert_close(axis[:, :2], mirrored, atol=1e-9, rtol=0)
    torch.testing.assert_close(axis[:, 2], box_frame[:, 2], atol=1e-12, rtol=0)
    assert axis_flipped(edge).tolist() == [True, False, True, True, False]
    # the folded heading is the box's own exactly when not flipped (away from the fold, where
    # the two can differ by one rounding step: the targets follow axis_flipped itself)
    h = boxes[5:, 6]
    folded = limit_period(h, 0.5, math.pi)
    assert torch.equal(axis_flipped(h), limit_period(folded - h).abs() > 1)
    # float32 at the demo's anchor rotation, a hair below pi/2: not flipped, and the axis
    # targets equal the box frame's
    near = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 1.5707963]], dtype=torch.float32)
    pt = torch.tensor([[0.3, 1.2, 0.1]])
    assert not bool(axis_flipped(near[:, 6]))
    assert torch.equal(part_location_targets(pt, near, frame="axis"), part_location_targets(pt, near))
    with pytest.raises(ValueError, match="frame"):
        part_location_targets(p, b, frame="heading")
