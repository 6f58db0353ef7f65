"""parta2.data.augment: points and boxes move together."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from parta2.data.augment import (
    augment_frame,
    flip_x,
    random_flip_x,
    random_rotation,
    random_scaling,
    rotate_z,
    scale,
)
from parta2.data.config import AugmentConfig
from parta2.geometry import points_in_boxes_mask
from parta2.structures import Frame


def part_locations(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N, 3) part location of every point in every box (DESIGN §2), float64."""
    p = points[None, :, :3].astype(np.float64) - boxes[:, None, :3]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    local = np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)
    return local / boxes[:, None, 3:6] + 0.5


def make_scene(seed: int, m: int = 4, per_box: int = 40, background: int = 200):
    rng = np.random.default_rng(seed)
    boxes = np.stack([
        rng.uniform(5, 60, m), rng.uniform(-30, 30, m), rng.uniform(-1.5, 0.0, m),
        rng.uniform(1.0, 5.0, m), rng.uniform(0.5, 2.0, m), rng.uniform(1.0, 2.0, m),
        rng.uniform(-math.pi, math.pi, m),
    ], 1).astype(np.float32)
    parts = rng.uniform(0.05, 0.95, (m, per_box, 3))
    local = (parts - 0.5) * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    world = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1],
                      local[..., 2]], -1) + boxes[:, None, :3]
    bg = np.stack([rng.uniform(0, 70, background), rng.uniform(-40, 40, background),
                   rng.uniform(-3, 1, background)], 1)
    xyz = np.concatenate([world.reshape(-1, 3), bg])
    points = np.concatenate([xyz, rng.random((len(xyz), 1))], 1).astype(np.float32)
    return points, boxes


def inside(points, boxes):
    return points_in_boxes_mask(torch.from_numpy(points), torch.from_numpy(boxes)).numpy()


def check_consistent(points, boxes, points2, boxes2, mirrored=False):
    """Same membership; same part locations — except that a mirror (the flip) swaps
    the box's left and right: part y -> 1 - y (x and z unchanged)."""
    before = inside(points, boxes)
    after = inside(points2, boxes2)
    assert before.sum() > 0
    np.testing.assert_array_equal(before, after)
    pl1 = part_locations(points, boxes)[before]
    pl2 = part_locations(points2, boxes2)[after]
    if mirrored:
        pl2[:, 1] = 1.0 - pl2[:, 1]
    np.testing.assert_allclose(pl1, pl2, atol=1e-4)
    assert np.all(boxes2[:, 6] >= -math.pi) and np.all(boxes2[:, 6] < math.pi)
    np.testing.assert_array_equal(points[:, 3], points2[:, 3])  # intensity untouched


AUGMENTS = {
    "flip": lambda p, b, rng: random_flip_x(p, b, rng, prob=1.0),
    "rotation": lambda p, b, rng: random_rotation(p, b, rng, (-math.pi / 4, math.pi / 4)),
    "scaling": lambda p, b, rng: random_scaling(p, b, rng, (0.95, 1.05)),
    "all": lambda p, b, rng: (lambda f: (f.points, f.gt_boxes))(
        augment_frame(Frame("x", p, gt_boxes=b), AugmentConfig(flip_prob=1.0), rng)),
}


@pytest.mark.parametrize("name", list(AUGMENTS))
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_points_stay_in_their_boxes_with_same_part_location(name, seed):
    points, boxes = make_scene(seed)
    p2, b2 = AUGMENTS[name](points, boxes, np.random.default_rng(seed))
    check_consistent(points, boxes, p2, b2, mirrored=name in ("flip", "all"))


def test_flip_twice_is_identity_and_inputs_untouched():
    points, boxes = make_scene(3)
    p0, b0 = points.copy(), boxes.copy()
    p2, b2 = flip_x(*flip_x(points, boxes))
    np.testing.assert_array_equal(points, p0)
    np.testing.assert_array_equal(boxes, b0)
    np.testing.assert_array_equal(p2, points)
    np.testing.assert_allclose(b2[:, :6], boxes[:, :6])
    dh = (b2[:, 6] - boxes[:, 6] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dh, 0, atol=1e-6)


def test_flip_mirrors_y_and_heading():
    points = np.array([[1.0, 2.0, 0.5, 0.3]], np.float32)
    boxes = np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.5]], np.float32)
    p, b = flip_x(points, boxes)
    assert p.tolist() == [[1.0, -2.0, 0.5, pytest.approx(0.3)]]
    np.testing.assert_allclose(b, [[1.0, -2.0, 0.0, 4.0, 2.0, 1.5, -0.5]])


def test_rotation_and_scaling_exact_values():
    points = np.array([[1.0, 0.0, 0.5, 0.0]], np.float32)
    boxes = np.array([[1.0, 0.0, 0.0, 4.0, 2.0, 1.5, 3.0]], np.float32)
    p, b = rotate_z(points, boxes, math.pi / 2)
    np.testing.assert_allclose(p[0, :3], [0.0, 1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(b[0, 6], 3.0 + math.pi / 2 - 2 * math.pi, atol=1e-6)  # wrapped
    p, b = scale(points, boxes, 1.05)
    np.testing.assert_allclose(b[0, :6], np.array([1.0, 0.0, 0.0, 4.0, 2.0, 1.5]) * 1.05, rtol=1e-6)
    np.testing.assert_allclose(b[0, 6], 3.0)


def test_same_seed_same_result_and_ranges():
    points, boxes = make_scene(5)
    cfg = AugmentConfig()
    f = Frame("x", points, gt_boxes=boxes)
    a = augment_frame(f, cfg, np.random.default_rng(11))
    b = augment_frame(f, cfg, np.random.default_rng(11))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.gt_boxes, b.gt_boxes)
    # scale factors stay in [0.95, 1.05]
    for s in range(20):
        out = augment_frame(f, cfg, np.random.default_rng(s))
        ratio = out.gt_boxes[:, 3] / boxes[:, 3]
        assert np.all(ratio >= 0.95 - 1e-6) and np.all(ratio <= 1.05 + 1e-6)


def test_disabled_is_identity():
    points, boxes = make_scene(6)
    out = augment_frame(Frame("x", points, gt_boxes=boxes), AugmentConfig(enabled=False),
                        np.random.default_rng(0))
    np.testing.assert_array_equal(out.points, points)
    np.testing.assert_array_equal(out.gt_boxes, boxes)
