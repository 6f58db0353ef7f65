"""The box frame (points_to_box_frame / box_frame_to_points) and the candidate search
(box_candidates) against brute-force per-box loops with explicit cos / sin."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from parta2.geometry import (
    POINT_IN_BOX_EPS,
    box_candidates,
    box_frame_to_points,
    points_to_box_frame,
)
from tests.geometry.conftest import random_boxes


def brute_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Row-aligned box-frame coordinates, one box at a time with math.cos / math.sin."""
    out = np.empty((len(points), 3))
    for i, ((px, py, pz), (x, y, z, _, _, _, h)) in enumerate(zip(points[:, :3], boxes)):
        c, s = math.cos(h), math.sin(h)
        out[i] = ((px - x) * c + (py - y) * s, -(px - x) * s + (py - y) * c, pz - z)
    return out


def brute_inside(points: np.ndarray, boxes: np.ndarray, margin: float) -> set[tuple[int, int]]:
    """(point, box) pairs within ``margin`` of the box, by an explicit loop over boxes."""
    pairs = set()
    for j, b in enumerate(boxes):
        local = brute_local(points, np.repeat(b[None], len(points), 0))
        inside = (np.abs(local) <= b[3:6] / 2 + margin).all(1)
        pairs |= {(int(i), j) for i in np.flatnonzero(inside)}
    return pairs


def test_matches_brute_force_numpy_and_torch():
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 300, spread=5)
    pts = np.column_stack([rng.uniform(-6, 6, (300, 3)), rng.random(300)])  # extra channel ignored
    ref = brute_local(pts, boxes)
    got_np = points_to_box_frame(pts, boxes)
    assert isinstance(got_np, np.ndarray) and got_np.shape == (300, 3)
    np.testing.assert_allclose(got_np, ref, rtol=0, atol=1e-12)
    got_t = points_to_box_frame(torch.tensor(pts), torch.tensor(boxes))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == torch.float64
    np.testing.assert_allclose(got_t.numpy(), ref, rtol=0, atol=1e-12)
    got32 = points_to_box_frame(torch.tensor(pts, dtype=torch.float32), torch.tensor(boxes, dtype=torch.float32))
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.numpy(), ref, rtol=0, atol=1e-4)


def test_inverse_round_trip_and_corners():
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 200, spread=50)
    pts = rng.uniform(-60, 60, (200, 3))
    for lib in (np.asarray, torch.tensor):
        p, b = lib(pts), lib(boxes)
        back = box_frame_to_points(points_to_box_frame(p, b), b)
        np.testing.assert_allclose(np.asarray(back), pts, rtol=0, atol=1e-11)
    # a box-frame corner (dx/2, dy/2, dz/2) goes to the brute-force rotated corner
    corner = boxes[:, 3:6] / 2
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    want = np.column_stack([boxes[:, 0] + corner[:, 0] * c - corner[:, 1] * s,
                            boxes[:, 1] + corner[:, 0] * s + corner[:, 1] * c, boxes[:, 2] + corner[:, 2]])
    np.testing.assert_allclose(box_frame_to_points(corner, boxes), want, rtol=0, atol=1e-12)


def test_hand_cases_zero_heading_pi_and_faces():
    box = np.array([2.0, -3.0, 0.5, 4.0, 2.0, 1.0, 0.0])
    p = np.array([[3.0, -2.5, 1.0], [2.0, -3.0, 0.5]])
    # heading 0: the frame is a pure translation, exactly
    np.testing.assert_array_equal(points_to_box_frame(p, box), p - box[:3])
    # heading pi: x and y flip (up to the rounding of sin(pi) ~ 1e-16)
    flipped = box.copy()
    flipped[6] = math.pi
    np.testing.assert_allclose(points_to_box_frame(p, flipped), (p - box[:3]) * [-1, -1, 1], atol=1e-15)
    # heading pi/2: x' = y - cy, y' = -(x - cx)
    quarter = box.copy()
    quarter[6] = math.pi / 2
    d = p - box[:3]
    np.testing.assert_allclose(points_to_box_frame(p, quarter), np.column_stack([d[:, 1], -d[:, 0], d[:, 2]]),
                               atol=1e-15)
    # points on the faces land on +-half the size, whatever the heading
    for h in (0.0, math.pi, -math.pi / 2, 0.7, -2.5):
        b = box.copy()
        b[6] = h
        signs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, -1, 1]])
        face_local = signs * b[3:6] / 2
        face = box_frame_to_points(face_local, b)
        np.testing.assert_allclose(points_to_box_frame(face, b), face_local, atol=1e-14)
        pi, bi = box_candidates(torch.tensor(face), torch.tensor(b[None]))
        assert sorted(pi.tolist()) == list(range(len(signs))) and (bi == 0).all()


def test_box_index_and_broadcast_give_the_row_aligned_bits():
    rng = np.random.default_rng(2)
    boxes = random_boxes(rng, 17, spread=20)
    idx = rng.integers(0, 17, 500)
    pts = rng.uniform(-25, 25, (500, 3))
    for dtype in (np.float32, np.float64):
        b, p = boxes.astype(dtype), pts.astype(dtype)
        np.testing.assert_array_equal(points_to_box_frame(p, b, idx), points_to_box_frame(p, b[idx]))
        np.testing.assert_array_equal(box_frame_to_points(p, b, idx), box_frame_to_points(p, b[idx]))
        tb, tp, ti = torch.from_numpy(b), torch.from_numpy(p), torch.from_numpy(idx)
        assert torch.equal(points_to_box_frame(tp, tb, ti), points_to_box_frame(tp, tb[ti]))
        assert torch.equal(box_frame_to_points(tp, tb, ti), box_frame_to_points(tp, tb[ti]))
    # (R, 1, 1, 7) boxes against (R, X, Y, 3) points: the same as row-aligned
    grid = torch.from_numpy(rng.uniform(-25, 25, (17, 4, 5, 3)))
    tb = torch.from_numpy(boxes)
    flat = points_to_box_frame(grid.reshape(-1, 3), tb.repeat_interleave(20, 0))
    assert torch.equal(points_to_box_frame(grid, tb.view(17, 1, 1, 7)).reshape(-1, 3), flat)


def test_gradients_flow_to_points_and_boxes():
    rng = np.random.default_rng(3)
    p = torch.tensor(rng.uniform(-3, 3, (6, 3)), requires_grad=True)
    b = torch.tensor(random_boxes(rng, 6), requires_grad=True)
    torch.autograd.gradcheck(points_to_box_frame, (p, b))
    torch.autograd.gradcheck(box_frame_to_points, (p, b))


_coord = st.floats(-30, 30, allow_nan=False, width=64)
_size = st.floats(0.0, 6, allow_nan=False, width=64)
_angle = st.floats(-7, 7, allow_nan=False, width=64)
_box = st.tuples(_coord, _coord, _coord, _size, _size, _size, _angle)


@settings(max_examples=80, deadline=None)
@given(
    st.lists(_box, min_size=1, max_size=12),
    hnp.arrays(np.float64, st.tuples(st.integers(1, 300), st.just(3)),
               elements=st.floats(-35, 35, allow_nan=False, width=64)),
    st.sampled_from([torch.float32, torch.float64]),
)
def test_hypothesis_candidates_cover_brute_force(boxes, pts, dtype):
    boxes = np.array(boxes)
    # half the points on the faces and corners of the boxes, where the exact test is tight
    which = np.arange(len(pts)) % len(boxes)
    signs = np.random.default_rng(len(pts)).choice([-1.0, 0.0, 1.0], (len(pts), 3))
    on_face = box_frame_to_points(signs * boxes[which, 3:6] / 2, boxes, which)
    pts = np.where((np.arange(len(pts)) % 2 == 0)[:, None], on_face, pts)
    pts_t, boxes_t = torch.tensor(pts, dtype=dtype), torch.tensor(boxes, dtype=dtype)
    pt_idx, box_idx = box_candidates(pts_t, boxes_t, POINT_IN_BOX_EPS)
    assert pt_idx.dtype == box_idx.dtype == torch.int64
    assert bool((box_idx[1:] >= box_idx[:-1]).all())  # grouped by box
    cand = set(zip(pt_idx.tolist(), box_idx.tolist()))
    assert len(cand) == pt_idx.numel()  # no pair twice
    # every pair the float64 test (with the tolerance) accepts, on the inputs as given
    want = brute_inside(pts_t.double().numpy(), boxes_t.double().numpy(), POINT_IN_BOX_EPS)
    assert want <= cand


@pytest.mark.parametrize("n_points, n_boxes", [(0, 3), (5, 0), (0, 0)])
def test_candidates_of_empty_inputs(n_points, n_boxes):
    pt_idx, box_idx = box_candidates(torch.zeros(n_points, 3), torch.ones(n_boxes, 7))
    assert pt_idx.shape == box_idx.shape == (0,)


def test_non_finite_points_are_never_candidates():
    pts = torch.tensor([[0.0, 0, 0], [float("nan"), 0, 0], [0, float("inf"), 0], [0.1, 0.1, 0.1]])
    pt_idx, _ = box_candidates(pts, torch.tensor([[0.0, 0, 0, 1, 1, 1, 0.3]]))
    assert sorted(pt_idx.tolist()) == [0, 3]
