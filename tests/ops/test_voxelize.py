"""parta2.ops.voxelize against a slow, obvious reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from parta2.ops import voxel_centers, voxelize

VOXEL = (0.5, 0.5, 0.25)
RANGE = (0.0, -2.0, -1.0, 4.0, 2.0, 1.0)  # grid nx 8, ny 8, nz 8


def reference(points: np.ndarray, voxel, pcr, max_points):
    """dict (z, y, x) -> (mean feature, count, first point index), a Python loop."""
    out: dict[tuple, list] = {}
    for i, p in enumerate(points):
        idx = [math.floor((float(p[a]) - pcr[a]) / voxel[a]) for a in range(3)]
        grid = [int(round((pcr[a + 3] - pcr[a]) / voxel[a])) for a in range(3)]
        if not all(0 <= idx[a] < grid[a] for a in range(3)):
            continue
        key = (idx[2], idx[1], idx[0])
        entry = out.setdefault(key, [[], i])
        if len(entry[0]) < max_points:
            entry[0].append(p.astype(np.float64))
    return {k: (np.mean(v[0], axis=0), len(v[0]), v[1]) for k, v in out.items()}


def random_points(rng, n, spread=1.3):
    lo = np.array(RANGE[:3]) - 0.3
    hi = np.array(RANGE[3:]) + 0.3
    xyz = rng.uniform(lo, hi, size=(n, 3))
    # many points share a few voxels: snap half of them onto a coarse lattice
    snap = rng.random(n) < 0.5
    xyz[snap] = np.round(xyz[snap] / spread) * spread + 0.01
    inten = rng.random((n, 1))
    return np.concatenate([xyz, inten], 1).astype(np.float32)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 300), max_points=st.integers(1, 6))
def test_mean_matches_bruteforce(seed, n, max_points):
    pts = random_points(np.random.default_rng(seed), n)
    res = voxelize(torch.from_numpy(pts), VOXEL, RANGE, max_points, max_voxels=10_000)
    ref = reference(pts, VOXEL, RANGE, max_points)
    assert len(res) == len(ref)
    got = {tuple(c): (f, k) for c, f, k in
           zip(res.coords.tolist(), res.features.numpy(), res.num_points.tolist())}
    assert set(got) == set(ref)
    for key, (mean, count, _) in ref.items():
        np.testing.assert_allclose(got[key][0], mean, rtol=1e-5, atol=1e-5)
        assert got[key][1] == count
    # sorted lexicographically by (z, y, x), unique
    keys = [tuple(c) for c in res.coords.tolist()]
    assert keys == sorted(set(keys))
    assert res.coords.dtype == torch.int64 and res.num_points.dtype == torch.int64
    assert res.features.dtype == torch.float32


def test_test_cap_keeps_earliest_voxels():
    pts = random_points(np.random.default_rng(1), 400, spread=0.01)
    ref = reference(pts, VOXEL, RANGE, 5)
    assert len(ref) > 20
    res = voxelize(torch.from_numpy(pts), VOXEL, RANGE, 5, max_voxels=20)
    assert len(res) == 20
    earliest = sorted(ref, key=lambda k: ref[k][2])[:20]
    assert {tuple(c) for c in res.coords.tolist()} == set(earliest)
    again = voxelize(torch.from_numpy(pts), VOXEL, RANGE, 5, max_voxels=20)
    assert torch.equal(res.coords, again.coords) and torch.equal(res.features, again.features)


def test_train_cap_random_subset_reproducible():
    pts = torch.from_numpy(random_points(np.random.default_rng(2), 400, spread=0.01))
    full = voxelize(pts, VOXEL, RANGE, 5, max_voxels=10_000)
    runs = [voxelize(pts, VOXEL, RANGE, 5, 30, torch.Generator().manual_seed(s)) for s in (7, 7, 8)]
    assert all(len(r) == 30 for r in runs)
    assert torch.equal(runs[0].coords, runs[1].coords)
    assert not torch.equal(runs[0].coords, runs[2].coords)
    # every kept voxel is one of the full set, with the same mean
    lookup = {tuple(c): f for c, f in zip(full.coords.tolist(), full.features)}
    for c, f in zip(runs[0].coords.tolist(), runs[0].features):
        assert torch.allclose(lookup[tuple(c)], f)
    # no cap reached: the generator changes nothing
    same = voxelize(pts, VOXEL, RANGE, 5, 10_000, torch.Generator().manual_seed(3))
    assert torch.equal(same.coords, full.coords)


def test_point_cap_and_bounds():
    # 12 points in one voxel, the first 5 averaged
    pts = torch.zeros((12, 4))
    pts[:, 0] = 0.1
    pts[:, 3] = torch.arange(12.0)
    res = voxelize(pts, VOXEL, RANGE, 5, 10)
    assert res.num_points.tolist() == [5]
    assert res.features[0, 3].item() == pytest.approx(2.0)
    # lower bound inclusive, upper bound exclusive, NaN dropped
    edge = torch.tensor([[0.0, -2.0, -1.0, 1.0], [4.0, 0.0, 0.0, 1.0],
                         [float("nan"), 0.0, 0.0, 1.0]])
    res = voxelize(edge, VOXEL, RANGE, 5, 10)
    assert res.coords.tolist() == [[0, 0, 0]]


def test_empty_and_float64():
    res = voxelize(torch.zeros((0, 4), dtype=torch.float64), VOXEL, RANGE)
    assert res.features.shape == (0, 4) and res.coords.shape == (0, 3)
    pts = torch.from_numpy(random_points(np.random.default_rng(3), 50)).double()
    res = voxelize(pts, VOXEL, RANGE)
    assert res.features.dtype == torch.float64


def test_default_grid_and_centres_roundtrip():
    pcr = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    vs = (0.05, 0.05, 0.1)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand((5000, 4), generator=g) * torch.tensor([70.4, 80.0, 4.0, 1.0])
    pts[:, 1] -= 40.0
    pts[:, 2] -= 3.0
    res = voxelize(pts, vs, pcr, 5, 16000)
    assert res.coords[:, 0].max() < 40 and res.coords[:, 1].max() < 1600
    assert res.coords[:, 2].max() < 1408
    centres = voxel_centers(res.coords, vs, pcr)
    again = voxelize(torch.cat([centres, torch.zeros(len(centres), 1)], 1), vs, pcr, 5, 16000)
    assert torch.equal(again.coords, res.coords)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_cuda_matches_cpu():
    pts = torch.from_numpy(random_points(np.random.default_rng(4), 2000, spread=0.01))
    cpu = voxelize(pts, VOXEL, RANGE, 5, 40)
    gpu = voxelize(pts.cuda(), VOXEL, RANGE, 5, 40)
    assert torch.equal(cpu.coords, gpu.coords.cpu())
    assert torch.allclose(cpu.features, gpu.features.cpu(), atol=1e-6)
    g = torch.Generator(device="cuda").manual_seed(0)
    assert len(voxelize(pts.cuda(), VOXEL, RANGE, 5, 40, g)) == 40
