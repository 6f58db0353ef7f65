"""Rotated BEV / 3D IoU against shapely, plus hand-built edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from parta2.geometry import (
    intersection_bev,
    iou_3d,
    iou_3d_aligned,
    iou_bev,
    iou_bev_aligned,
    iou_bev_axis_aligned,
)
from tests.geometry.conftest import (
    bev_polygons,
    random_boxes,
    shapely_iou_aligned,
    shapely_iou_pairwise,
)

TOL = 1e-5


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def box(x=0.0, y=0.0, z=0.0, dx=2.0, dy=1.0, dz=1.0, h=0.0) -> list[float]:
    return [x, y, z, dx, dy, dz, h]


# --------------------------------------------------------------------------- shapely references


def test_random_pairs_match_shapely_bev_and_3d():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 3000), random_boxes(rng, 3000)
    for fn, three_d in ((iou_bev_aligned, False), (iou_3d_aligned, True)):
        got = fn(t64(a), t64(b)).numpy()
        ref = shapely_iou_aligned(a, b, three_d)
        assert (ref > 0).sum() > 800  # the test exercises real overlaps
        np.testing.assert_allclose(got, ref, atol=TOL, rtol=0)


def test_pairwise_matches_shapely():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 60), random_boxes(rng, 45)
    np.testing.assert_allclose(iou_bev(t64(a), t64(b)).numpy(), shapely_iou_pairwise(a, b), atol=TOL)
    np.testing.assert_allclose(
        iou_3d(t64(a), t64(b)).numpy(), shapely_iou_pairwise(a, b, True), atol=TOL
    )
    inter = intersection_bev(t64(a), t64(b)).numpy()
    pa, pb = bev_polygons(a), bev_polygons(b)
    import shapely

    ref = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    np.testing.assert_allclose(inter, ref, atol=TOL)


_coord = st.floats(-4, 4, allow_nan=False, width=64)
_size = st.floats(0.05, 5, allow_nan=False, width=64)
_angle = st.floats(-7, 7, allow_nan=False, width=64)
_box = st.tuples(_coord, _coord, _coord, _size, _size, _size, _angle)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_box, _box), min_size=1, max_size=16))
def test_hypothesis_pairs_match_shapely(pairs):
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    np.testing.assert_allclose(iou_bev_aligned(t64(a), t64(b)).numpy(), shapely_iou_aligned(a, b), atol=TOL)
    np.testing.assert_allclose(
        iou_3d_aligned(t64(a), t64(b)).numpy(), shapely_iou_aligned(a, b, True), atol=TOL
    )


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(np.float64, (8, 7), elements=st.floats(0.1, 3, width=64)),
    st.integers(0, 3),
    st.floats(-math.pi, math.pi, width=64),
)
def test_hypothesis_derived_pairs(base, kind, angle):
    """Adversarial pairs: shared edges, shared corners, contained, identical, parallel offset."""
    a = base.copy()
    a[:, 6] = angle
    b = a.copy()
    c, s = math.cos(angle), math.sin(angle)
    if kind == 0:  # shares the +x face
        b[:, 0] += a[:, 3] * c
        b[:, 1] += a[:, 3] * s
        b[:, 3] = a[:, 3]
    elif kind == 1:  # shares only a corner
        b[:, 0] += a[:, 3] * c - a[:, 4] * s
        b[:, 1] += a[:, 3] * s + a[:, 4] * c
    elif kind == 2:  # contained
        b[:, 3:6] *= 0.5
    else:  # parallel, shifted sideways by a third of the width
        b[:, 0] -= a[:, 4] / 3 * s
        b[:, 1] += a[:, 4] / 3 * c
    got = iou_bev_aligned(t64(a), t64(b)).numpy()
    # The exact IoU of each construction is known in closed form: touching boxes 0, the
    # half-size box inside 1/4, the sideways third-of-the-width shift (2/3) / (4/3) = 1/2.
    # (shapely is not the oracle here: GEOS 3.x returned a whole box as the intersection of
    # two thin boxes sharing a face — seen for dx 0.1, dy 1.875, heading 2.805.)
    exact = {0: 0.0, 1: 0.0, 2: 0.25, 3: 0.5}[kind]
    np.testing.assert_allclose(got, exact, atol=TOL)
    if kind >= 2:  # away from the degenerate touching cases shapely agrees too
        np.testing.assert_allclose(got, shapely_iou_aligned(a, b), atol=TOL)


# --------------------------------------------------------------------------- hand cases


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identical_rotated_boxes_are_one(device, dtype):
    rng = np.random.default_rng(2)
    b = torch.as_tensor(random_boxes(rng, 50, spread=60), dtype=dtype, device=device)
    for fn in (iou_bev_aligned, iou_3d_aligned):
        out = fn(b, b)
        assert out.dtype == dtype and out.device.type == device
        assert torch.all((out - 1).abs() < 1e-6)
    assert torch.all((iou_bev(b, b).diagonal() - 1).abs() < 1e-6)
    assert torch.all((iou_3d(b, b).diagonal() - 1).abs() < 1e-6)


@pytest.mark.parametrize("angle", [0.0, 0.3, math.pi / 4, math.pi / 2, 2.0, -2.9])
def test_edge_sharing_and_touching_are_zero(angle):
    c, s = math.cos(angle), math.sin(angle)
    a = box(h=angle, dx=2.0, dy=1.0)
    right = box(x=2 * c, y=2 * s, h=angle)  # shares the front face
    left = box(x=-s, y=c, h=angle)  # shares the left face
    corner = box(x=2 * c - s, y=2 * s + c, h=angle)  # shares one corner
    above = box(z=1.0, h=angle)  # stacked: shares the top face (3D only)
    b = t64([right, left, corner, above])
    aa = t64([a] * 4)
    bev = iou_bev_aligned(aa, b)
    assert torch.all(bev[:3].abs() < 1e-6)
    assert abs(bev[3].item() - 1) < 1e-12
    assert torch.all(iou_3d_aligned(aa, b).abs() < 1e-6)


def test_parallel_edges_containment_and_cross():
    a = t64([box(dx=4, dy=2)] * 4)
    b = t64(
        [
            box(x=1, dx=4, dy=2),  # parallel, overlap 3x2 -> 6 / 10
            box(dx=2, dy=1, h=0.3),  # contained (rotated, inside)
            box(dx=8, dy=1, h=math.pi / 2),  # a cross
            box(x=0.5, y=0.5, dx=4, dy=2, h=math.pi),  # flipped heading, offset
        ]
    )
    got = iou_bev_aligned(a, b).numpy()
    inter3 = 1.0 * 2.0  # cross: b is 1 wide along x, spans y by 8 -> 1 x 2 inside a
    expected = [6 / 10, 2 / 8, inter3 / (8 + 8 - inter3), (3.5 * 1.5) / (16 - 3.5 * 1.5)]
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_degenerate_boxes_give_zero_without_nan():
    a = t64([box(dx=0.0), box(dy=0.0), box(dx=0, dy=0), box(dz=0.0), box()])
    b = t64([box(), box(), box(dx=0, dy=0), box(), box(dx=0)])
    for fn in (iou_bev_aligned, iou_3d_aligned):
        out = fn(a, b)
        assert torch.isfinite(out).all()
    assert torch.all(iou_bev_aligned(a, b)[[0, 1, 2, 4]] == 0)
    assert torch.all(iou_3d_aligned(a, b) == 0)
    m = iou_3d(a, b)
    assert torch.isfinite(m).all() and m.max() <= 1


def test_far_from_origin_float32_is_exact():
    rng = np.random.default_rng(3)
    a = random_boxes(rng, 500)
    b = a.copy()
    b[:, 0:2] += rng.normal(0, 0.7, (500, 2))
    b[:, 6] += rng.normal(0, 0.3, 500)
    shift = np.array([65.0, -38.0])
    a[:, :2] += shift
    b[:, :2] += shift
    got = iou_bev_aligned(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))
    # reference on the float32-rounded inputs
    ref = shapely_iou_aligned(a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(got.numpy(), ref, atol=TOL)


def test_empty_inputs(device):
    e = torch.zeros(0, 7, device=device)
    b = torch.tensor([box()], device=device)
    assert iou_bev(e, b).shape == (0, 1)
    assert iou_3d(b, e).shape == (1, 0)
    assert iou_bev_aligned(e, e).shape == (0,)
    assert iou_3d_aligned(e, e).shape == (0,)
    assert iou_bev_axis_aligned(e, b).shape == (0, 1)
    assert intersection_bev(b, e).shape == (1, 0)


def test_pairwise_equals_aligned_on_scene(device):
    rng = np.random.default_rng(4)
    a = torch.as_tensor(random_boxes(rng, 300, spread=20), device=device)
    b = torch.as_tensor(random_boxes(rng, 200, spread=20), device=device)
    full = iou_3d(a, b)
    ia, ib = torch.meshgrid(torch.arange(300, device=device), torch.arange(200, device=device), indexing="ij")
    ref = iou_3d_aligned(a[ia.reshape(-1)], b[ib.reshape(-1)]).reshape(300, 200)
    torch.testing.assert_close(full, ref, atol=1e-12, rtol=0)
    assert (full > 0).sum() > 50


# --------------------------------------------------------------------------- axis-aligned


def test_axis_aligned_equals_rotated_at_right_angles():
    rng = np.random.default_rng(5)
    a, b = random_boxes(rng, 40), random_boxes(rng, 30)
    a[:, 6] = rng.choice([0, math.pi / 2, math.pi, -math.pi / 2], 40)
    b[:, 6] = rng.choice([0, math.pi / 2, math.pi, -math.pi / 2], 30)
    np.testing.assert_allclose(iou_bev_axis_aligned(t64(a), t64(b)).numpy(), shapely_iou_pairwise(a, b), atol=1e-9)


def test_axis_aligned_snaps_to_nearest_axis():
    a = t64([box(dx=4, dy=2, h=0.2), box(dx=4, dy=2, h=1.3), box(dx=4, dy=2, h=-2.0)])
    snapped = t64([box(dx=4, dy=2), box(dx=2, dy=4), box(dx=2, dy=4)])
    got = iou_bev_axis_aligned(a, snapped).diagonal()
    np.testing.assert_allclose(got.numpy(), 1.0, atol=1e-12)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "fn", [iou_bev, iou_3d, iou_bev_aligned, iou_3d_aligned, iou_bev_axis_aligned, intersection_bev]
)
def test_bad_input_raises_naming_argument(fn):
    good = torch.zeros(3, 7)
    good[:, 3:6] = 1
    with pytest.raises(ValueError, match=r"argument 'a' must be \(N,7\), got \(3,6\)"):
        fn(torch.zeros(3, 6), good)
    bad = good.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="argument 'b' contains non-finite"):
        fn(good, bad)
    bad = good.clone()
    bad[0, 4] = float("inf")
    with pytest.raises(ValueError, match="argument 'a'"):
        fn(bad, good)
    with pytest.raises(ValueError, match="argument 'b'"):
        fn(good, "boxes")


def test_aligned_needs_same_length():
    with pytest.raises(ValueError, match="same N"):
        iou_bev_aligned(torch.ones(3, 7), torch.ones(2, 7))
