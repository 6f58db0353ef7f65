"""The simulated LiDAR: primitive intersections, angular culling, ground, return model."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.data.synthetic import GroundModel, Lidar, LidarConfig, hdl64_elevations, random_scene
from parta2.data.synthetic.ground import SURF_KERB, SURF_ROAD, SURF_SIDEWALK
from parta2.data.synthetic.primitives import (
    BOX,
    CYL_Y,
    CYL_Z,
    ELLIPSOID,
    PrimitiveSet,
    intersect,
    local_origin,
)


def _inside(kind: int, p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Slow, obvious membership of local points p (K,3) in the primitives (K,3 half)."""
    if kind == BOX:
        return (np.abs(p) <= half).all(axis=1)
    if kind == CYL_Z:
        return (p[:, 0] ** 2 + p[:, 1] ** 2 <= half[:, 0] ** 2) & (np.abs(p[:, 2]) <= half[:, 2])
    if kind == CYL_Y:
        return (p[:, 0] ** 2 + p[:, 2] ** 2 <= half[:, 0] ** 2) & (np.abs(p[:, 1]) <= half[:, 1])
    return ((p / half) ** 2).sum(axis=1) <= 1.0


@pytest.mark.parametrize("kind", [BOX, CYL_Z, CYL_Y, ELLIPSOID])
def test_intersection_matches_ray_marching(kind):
    """The analytic entry range equals the first inside sample of a fine ray march."""
    rng = np.random.default_rng(kind)
    K = 400
    half = rng.uniform(0.2, 2.0, (K, 3))
    if kind == CYL_Z:
        half[:, 1] = half[:, 0]
    if kind == CYL_Y:
        half[:, 2] = half[:, 0]
    o = rng.uniform(-6, 6, (K, 3))
    outside = ~_inside(kind, o, half)
    o, half = o[outside][:300], half[outside][:300]
    target = rng.uniform(-1, 1, o.shape) * half  # aim at (mostly) the primitive
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, cos = intersect(kind, o, d, half)
    step = 1e-3
    ts = np.arange(0, 25, step)
    first = np.full(len(o), np.inf)
    for i in range(len(o)):
        inside = _inside(kind, o[i] + ts[:, None] * d[i], np.broadcast_to(half[i], (ts.size, 3)))
        if inside.any():
            first[i] = ts[np.argmax(inside)]
    hit = np.isfinite(first)
    assert hit.sum() > 100  # most rays are aimed at the primitive
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], first[hit], atol=2 * step)
    assert np.all((cos[hit] >= 0) & (cos[hit] <= 1 + 1e-9))


def test_box_incidence_is_the_face_normal():
    o = np.array([[-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [np.cos(0.2), np.sin(0.2), 0.0]])
    t, cos = intersect(BOX, o, d, np.ones((2, 3)))
    np.testing.assert_allclose(t, [4.0, 4.0 / np.cos(0.2)])
    np.testing.assert_allclose(cos, [1.0, np.cos(0.2)])


def test_hdl64_pattern():
    el = np.rad2deg(hdl64_elevations(64))
    assert el.shape == (64,) and np.all(np.diff(el) < 0)
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    el32 = np.rad2deg(hdl64_elevations(32))
    assert el32[0] == pytest.approx(2.0) and el32[-1] == pytest.approx(-24.9)


def _random_prims(rng, n=60) -> PrimitiveSet:
    kind = rng.integers(0, 4, n).astype(np.int8)
    half = rng.uniform(0.1, 3.0, (n, 3))
    half[kind == CYL_Z, 1] = half[kind == CYL_Z, 0]
    half[kind == CYL_Y, 2] = half[kind == CYL_Y, 0]
    r = rng.uniform(2.0, 40.0, n)
    a = rng.uniform(-np.pi, np.pi, n)
    center = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-3, 4, n)], 1)
    # a few that straddle the sensor's vertical axis or sit right above it
    center[:3, :2] = [[0.3, 0.2], [-0.5, 0.0], [0.0, -1.0]]
    center[:3, 2] = [4.0, -5.0, 6.0]
    return PrimitiveSet(kind, center, half, rng.uniform(-np.pi, np.pi, n), np.full(n, 0.5),
                        np.zeros(n), np.arange(n))


def test_angular_culling_loses_no_hit():
    """Culled casting finds exactly the nearest hits of the brute-force rays x primitives test."""
    rng = np.random.default_rng(0)
    prims = _random_prims(rng)
    lidar = Lidar(LidarConfig(beams=16, columns=360))
    ray, prim, t, _ = lidar.intersect_all(prims)
    depth = np.full(lidar.num_rays, np.inf)
    np.minimum.at(depth, ray, t)
    # brute force: every ray against every primitive
    R, P = lidar.num_rays, len(prims)
    o = local_origin(prims.center, prims.yaw)
    ref = np.full(R, np.inf)
    for p in range(P):
        c, s = np.cos(prims.yaw[p]), np.sin(prims.yaw[p])
        dw = lidar.ray_dir
        d = np.stack([c * dw[:, 0] + s * dw[:, 1], -s * dw[:, 0] + c * dw[:, 1], dw[:, 2]], 1)
        tp, _ = intersect(int(prims.kind[p]), np.broadcast_to(o[p], (R, 3)), d,
                          np.broadcast_to(prims.half[p], (R, 3)))
        ref = np.minimum(ref, np.where(tp <= lidar.config.max_range, tp, np.inf))
    assert np.isfinite(ref).sum() > 500
    np.testing.assert_array_equal(depth, ref)


def test_flat_ground_ranges_and_kerb():
    g = GroundModel(z0=-1.73)
    d = np.array([[np.cos(-0.2), 0.0, np.sin(-0.2)], [np.cos(0.1), 0.0, np.sin(0.1)]])
    t, cos, surf, _ = g.cast(d, 120.0)
    np.testing.assert_allclose(t[0], 1.73 / np.sin(0.2))
    np.testing.assert_allclose(cos[0], np.sin(0.2))
    assert np.isinf(t[1])
    # A road 10 m wide along x with 0.15 m kerbs: rays towards +y land on the road, the
    # kerb face or the sidewalk, each at the right height.
    g = GroundModel(z0=-1.73, half_road=5.0, kerb_height=0.15)
    el = np.deg2rad(np.linspace(-30, -5, 400))
    d = np.stack([np.zeros_like(el), np.cos(el), np.sin(el)], 1)
    t, _, surf, _ = g.cast(d, 120.0)
    p = d * t[:, None]
    road, kerb, side = surf == SURF_ROAD, surf == SURF_KERB, surf == SURF_SIDEWALK
    assert road.any() and kerb.any() and side.any()
    np.testing.assert_allclose(p[road, 2], -1.73, atol=1e-9)
    np.testing.assert_allclose(p[side, 2], -1.58, atol=1e-9)
    np.testing.assert_allclose(p[kerb, 1], 5.0, atol=1e-3)
    assert np.all((p[kerb, 2] >= -1.73 - 1e-9) & (p[kerb, 2] <= -1.58 + 1e-9))
    assert np.all(p[road, 1] <= 5.0) and np.all(p[side, 1] >= 5.0)


def test_return_model_noise_dropout_intensity():
    """Range noise is ~2 cm and bounded, dropout a few %, intensity in [0, 1] in 0.01 steps."""
    cfg = LidarConfig(beams=32, columns=720)
    lidar = Lidar(cfg)
    g = GroundModel(z0=-1.73)
    scan = lidar.scan(PrimitiveSet.empty(), g, np.random.default_rng(0))
    p = scan.points
    true_t = 1.73 / -lidar.ray_dir[scan.point_ray, 2]
    err = np.linalg.norm(p[:, :3], axis=1) - true_t
    assert 0.012 < err.std() < 0.02
    assert np.abs(err).max() <= cfg.noise_clip * cfg.range_noise + 1e-4
    down = (lidar.ray_dir[:, 2] < 0) & (1.73 / -np.minimum(lidar.ray_dir[:, 2], -1e-9) < 120)
    kept = len(p) / down.sum()
    assert 0.85 < kept < 0.99
    assert p[:, 3].min() >= 0 and p[:, 3].max() <= 1
    np.testing.assert_allclose(p[:, 3] * 100, np.round(p[:, 3] * 100), atol=1e-3)
    assert p.dtype == np.float32 and p.shape[1] == 4


def test_random_scene_sweep_is_a_full_kitti_like_scan():
    rng = np.random.default_rng(5)
    scene = random_scene(rng)
    lidar = Lidar()
    scan = lidar.scan(scene.primitives(), scene.ground, rng)
    assert lidar.num_rays == 64 * 2083
    assert 100_000 <= len(scan.points) <= 130_000
    az = np.arctan2(scan.points[:, 1], scan.points[:, 0])
    hist, _ = np.histogram(az, bins=8, range=(-np.pi, np.pi))
    assert hist.min() > 5000  # full 360 degrees
    r = np.linalg.norm(scan.points[:, :3], axis=1)
    assert r.max() <= 120.0
