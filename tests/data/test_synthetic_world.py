"""The simulated world's statistics (issue #25): object sizes, car bodies, headings."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.data.synthetic import GroundModel, Scene, simulate_scene
from parta2.data.synthetic import objects as ob


def _truncated_normal_std(mean, std, lo, hi):
    """The std of a normal truncated to [lo, hi], by quadrature on a fine grid."""
    x = np.linspace(lo, hi, 200_001)
    p = np.exp(-0.5 * ((x - mean) / std) ** 2)
    p /= p.sum()
    m = (p * x).sum()
    return float(np.sqrt((p * (x - m) ** 2).sum())), float(m)


@pytest.mark.parametrize("name", ["Car", "Pedestrian", "Cyclist"])
def test_label_sizes_follow_the_configured_distribution(name):
    """Means and spreads of the template boxes match the truncated normals of SIZE_STATS
    (so a detector must learn sizes: the spread is not clipped away)."""
    rng = np.random.default_rng(5)
    sizes = np.array([ob.BUILDERS[name](rng).box_size for _ in range(1500)])
    for k, (m, s, lo, hi) in enumerate(ob.SIZE_STATS[name]):
        want_std, want_mean = _truncated_normal_std(m, s, lo, hi)
        assert want_std > 0.85 * s  # the truncation keeps most of the published spread
        got = sizes[:, k]
        assert abs(got.mean() - want_mean) < 4 * want_std / np.sqrt(len(got)) + 0.01
        assert got.std() == pytest.approx(want_std, rel=0.08)
        assert got.min() >= lo - 0.02 and got.max() <= hi + 0.02


def test_car_size_statistics_are_kittis():
    """The Car row is KITTI's published car statistics (module docstring)."""
    (ml, sl, *_), (mw, sw, *_), (mh, sh, *_) = ob.SIZE_STATS["Car"]
    assert (ml, sl, mw, sw, mh, sh) == (3.88, 0.43, 1.63, 0.10, 1.52, 0.13)


def test_body_types_occur_and_do_not_tell_the_size():
    """Every body type occurs; the size is drawn before (and independently of) the body."""
    rng = np.random.default_rng(7)
    counts = dict.fromkeys(ob.CAR_BODIES, 0)
    for _ in range(400):
        state = rng.bit_generator.state
        size = ob.sample_size("Car", rng)
        rng.bit_generator.state = state
        t = ob.car(rng)
        counts[t.variant] += 1
        assert np.allclose(t.box_size, size, atol=1e-9)
        for body in ob.CAR_BODIES:  # the same draws with any body give the same box
            other = np.random.default_rng()
            other.bit_generator.state = state
            assert np.allclose(ob.car(other, body=body).box_size, size, atol=1e-9)
    assert min(counts.values()) >= 20, counts


def _inside_share(template, heading, margin=0.1):
    """Share of an object's returns more than ``margin`` inside its label box's nearest
    side or top face (the object alone on flat ground, 9 m ahead and 3 m left)."""
    scene = Scene(GroundModel(z0=-1.73))
    obj = scene.add(template, 9.0, 3.0, heading)
    frame = simulate_scene(scene, seed=0)
    pts = frame.points[frame.point_owner == scene.objects.index(obj), :3].astype(np.float64)
    assert len(pts) > 300
    x, y, z, dx, dy, dz, yaw = obj.box
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * (pts[:, 0] - x) + s * (pts[:, 1] - y)
    ly = -s * (pts[:, 0] - x) + c * (pts[:, 1] - y)
    to_face = np.min(np.stack([dx / 2 - np.abs(lx), dy / 2 - np.abs(ly), dz / 2 - (pts[:, 2] - z)]),
                     axis=0)
    return float((to_face > margin).mean())


@pytest.mark.parametrize("heading", [0.6, 0.6 + np.pi, 2.0])
def test_car_points_are_not_all_on_the_box_faces(heading):
    """A car is not a box: many of its returns lie well inside its label box (bonnet,
    windscreen, cabin inset, wheels under the body), from the front, the back, the side."""
    b = ob._Builder("Car")
    b.box((-2.05, -0.8, 0.0), (2.05, 0.8, 1.43), 0.3)
    assert _inside_share(b.build(ob.LABEL_MARGIN), heading) < 0.02  # a box car: none
    for body in ob.CAR_BODIES:
        car = ob.car(np.random.default_rng(1), size=(4.2, 1.7, 1.5), body=body)
        assert _inside_share(car, heading) > 0.15, body
