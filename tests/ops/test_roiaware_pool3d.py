"""parta2.ops.roiaware_pool3d against a brute-force per-RoI, per-point loop."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
import torch

from parta2.ops import RoIPoolResult, roi_point_pairs, roiaware_pool3d
from parta2.ops.roiaware_pool3d import INSIDE_MARGIN

DEVICES = [
    "cpu",
    pytest.param(
        "cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    ),
]
DTYPES = [torch.float32, torch.float64]


# --------------------------------------------------------------------------- reference


def reference_members(rois, points, out_size):
    """dict (roi, ix, iy, iz) -> ascending point indices; one RoI, one point at a time.

    Mirrors the op's arithmetic in the inputs' dtype (numpy scalars; cos/sin from torch) so
    that points exactly on cell borders land in the same cell.
    """
    X, Y, Z = out_size
    scalar = np.float32 if rois.dtype == torch.float32 else np.float64
    margin = scalar(INSIDE_MARGIN)
    cos = torch.cos(rois[:, 6]).cpu().numpy()
    sin = torch.sin(rois[:, 6]).cpu().numpy()
    r = rois.cpu().numpy()
    p = points.cpu().numpy()
    members = defaultdict(list)
    for i in range(r.shape[0]):
        cx, cy, cz, dx, dy, dz = r[i, :6]
        hx, hy, hz = dx * scalar(0.5), dy * scalar(0.5), dz * scalar(0.5)
        for j in range(p.shape[0]):
            sx, sy = p[j, 0] - cx, p[j, 1] - cy
            lx = sx * cos[i] + sy * sin[i]
            ly = sy * cos[i] - sx * sin[i]
            lz = p[j, 2] - cz
            if not (abs(lz) <= hz and abs(lx) < hx + margin and abs(ly) < hy + margin):
                continue
            ix = min(max(math.floor((lx + hx) * scalar(X) / dx), 0), X - 1)
            iy = min(max(math.floor((ly + hy) * scalar(Y) / dy), 0), Y - 1)
            iz = min(max(math.floor((lz + hz) * scalar(Z) / dz), 0), Z - 1)
            members[(i, ix, iy, iz)].append(j)
    return members


def reference_pool(rois, points, features, out_size, mode, grad_out=None, max_points=None):
    """(pooled float64, occupied, grad_features float64 or None) by explicit loops."""
    out_size = (out_size,) * 3 if isinstance(out_size, int) else tuple(out_size)
    members = reference_members(rois, points, out_size)
    f = features.detach().double().cpu().numpy()
    n, c = f.shape
    pooled = np.zeros((rois.shape[0], *out_size, c))
    occupied = np.zeros((rois.shape[0], *out_size), dtype=bool)
    grad = np.zeros((n, c)) if grad_out is not None else None
    g = grad_out.double().cpu().numpy() if grad_out is not None else None
    for key, idx in members.items():
        idx = idx[:max_points] if max_points is not None else idx
        occupied[key] = True
        for ch in range(c):
            if mode == "avg":
                pooled[key + (ch,)] = sum(f[j, ch] for j in idx) / len(idx)
                if grad is not None:
                    for j in idx:
                        grad[j, ch] += g[key + (ch,)] / len(idx)
            else:
                best = idx[0]
                for j in idx[1:]:
                    if f[j, ch] > f[best, ch]:  # strict: ties keep the lowest index
                        best = j
                pooled[key + (ch,)] = f[best, ch]
                if grad is not None:
                    grad[best, ch] += g[key + (ch,)]
    return pooled, occupied, grad


# --------------------------------------------------------------------------- inputs


def random_scene(seed, num_rois=12, num_points=400, channels=3, dtype=torch.float64):
    """Rotated, overlapping RoIs around a few centres, plus heading-0 RoIs on a dyadic lattice
    whose cell borders the lattice points hit exactly; points clustered near the RoIs."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.rand(3, 3, generator=gen, dtype=torch.float64) * 8 - 4
    pick = torch.randint(0, 3, (num_rois,), generator=gen)
    rois = torch.cat(
        [
            centres[pick] + torch.randn(num_rois, 3, generator=gen, dtype=torch.float64) * 0.4,
            torch.rand(num_rois, 3, generator=gen, dtype=torch.float64) * 3 + 0.5,
            (torch.rand(num_rois, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi,
        ],
        dim=1,
    )
    # two axis-aligned RoIs: centre and size multiples of 1/4, cells of 1/8 or 1/16 m
    rois[0] = torch.tensor([0.25, -0.5, 0.0, 2.0, 1.5, 1.0, 0.0], dtype=torch.float64)
    rois[1] = torch.tensor([0.5, 0.0, 0.25, 1.0, 1.0, 0.5, 0.0], dtype=torch.float64)
    near = centres[torch.randint(0, 3, (num_points // 2,), generator=gen)]
    near = near + torch.randn(num_points // 2, 3, generator=gen, dtype=torch.float64)
    far = torch.rand(num_points // 4, 3, generator=gen, dtype=torch.float64) * 12 - 6
    lattice = torch.randint(-16, 17, (num_points - near.shape[0] - far.shape[0], 3), generator=gen)
    points = torch.cat([near, far, lattice.double() / 16])
    points = points[torch.randperm(points.shape[0], generator=gen)]
    features = torch.randn(points.shape[0], channels, generator=gen, dtype=torch.float64)
    return rois.to(dtype), points.to(dtype), features.to(dtype)


def check_against_reference(rois, points, features, out_size, mode, max_points=None, seed=0):
    features = features.clone().requires_grad_(True)
    out = roiaware_pool3d(rois, points, features, out_size, mode, max_points_per_voxel=max_points)
    grad_out = torch.randn(out.pooled.shape, generator=torch.Generator().manual_seed(seed))
    grad_out = grad_out.to(features.dtype).to(features.device)
    out.pooled.backward(grad_out)
    pooled, occupied, grad = reference_pool(
        rois, points, features, out_size, mode, grad_out, max_points
    )
    tol = 1e-12 if features.dtype == torch.float64 else 1e-5
    assert torch.equal(out.occupied.cpu(), torch.from_numpy(occupied))
    torch.testing.assert_close(out.pooled.detach().cpu().double(), torch.from_numpy(pooled),
                               rtol=tol, atol=tol)
    torch.testing.assert_close(features.grad.cpu().double(), torch.from_numpy(grad),
                               rtol=tol, atol=tol)
    return occupied


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("mode", ["max", "avg"])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_bruteforce_loop(device, dtype, mode, seed):
    rois, points, features = random_scene(seed, dtype=dtype)
    rois, points, features = rois.to(device), points.to(device), features.to(device)
    occupied = check_against_reference(rois, points, features, (4, 5, 3), mode, seed=seed)
    assert occupied.any(axis=(1, 2, 3)).sum() >= 8  # most RoIs see points
    assert occupied.sum() >= 100


@pytest.mark.parametrize("mode", ["max", "avg"])
def test_max_points_per_voxel_keeps_lowest_indices(mode):
    rois, points, features = random_scene(3, num_points=600)
    check_against_reference(rois, points, features, (2, 2, 2), mode, max_points=2)
    out_all = roiaware_pool3d(rois, points, features, 2, mode)
    out_cap = roiaware_pool3d(rois, points, features, 2, mode, max_points_per_voxel=10**6)
    torch.testing.assert_close(out_all.pooled, out_cap.pooled)  # avg: summation order


@pytest.mark.parametrize("dtype", DTYPES)
def test_points_on_cell_borders_and_faces(dtype):
    # heading 0, dyadic centre and size: cell borders are exactly representable
    roi = torch.tensor([[10.5, -3.25, -1.0, 2.0, 1.0, 0.5, 0.0]], dtype=dtype)
    out_size = (4, 4, 2)  # cells 0.5 x 0.25 x 0.25
    lx = torch.arange(0, 5, dtype=dtype) * 0.5 - 1.0  # -1.0 (lower face) ... 1.0 (upper face)
    ly = torch.arange(0, 5, dtype=dtype) * 0.25 - 0.5
    lz = torch.arange(0, 3, dtype=dtype) * 0.25 - 0.25
    grid = torch.stack(torch.meshgrid(lx, ly, lz, indexing="ij"), dim=-1).reshape(-1, 3)
    pairs = roi_point_pairs(roi, grid + roi[0, :3], out_size)
    assert pairs.point_index.numel() == grid.shape[0]  # faces are inside
    cell = torch.empty(grid.shape[0], 3, dtype=torch.long)
    cell[pairs.point_index] = pairs.cell
    # a point on an inner border goes to the upper cell; on the upper face to the last cell
    for axis, n in enumerate(out_size):
        k = torch.round((grid[:, axis] - grid[:, axis].min()) / (2.0 / 4, 1.0 / 4, 0.5 / 2)[axis])
        assert torch.equal(cell[:, axis], k.long().clamp(max=n - 1))


@pytest.mark.parametrize("dtype", DTYPES)
def test_inside_tolerance(dtype):
    roi = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 0.5, 0.0]], dtype=dtype)
    m = INSIDE_MARGIN
    local = torch.tensor(
        [
            [1.0 + 0.5 * m, 0.0, 0.0],  # x/y: margin band beyond the face is inside ...
            [-1.0 - 0.5 * m, 0.0, 0.0],
            [0.0, 0.5 + 0.5 * m, 0.0],
            [0.0, 0.0, 0.25],  # z faces: inclusive, no margin
            [0.0, 0.0, -0.25],
            [1.0 + 3 * m, 0.0, 0.0],  # ... beyond the margin is outside
            [0.0, -0.5 - 3 * m, 0.0],
            [0.0, 0.0, 0.25 + 3 * m],
            [float("nan"), 0.0, 0.0],  # non-finite points are in no RoI
            [0.0, float("inf"), 0.0],
        ],
        dtype=dtype,
    )
    pairs = roi_point_pairs(roi, local, (4, 4, 2))
    order = torch.argsort(pairs.point_index)
    assert pairs.point_index[order].tolist() == [0, 1, 2, 3, 4]
    assert pairs.cell[order].tolist() == [[3, 2, 1], [0, 2, 1], [2, 3, 1], [2, 2, 1], [2, 2, 0]]


def test_points_on_faces_of_rotated_rois():
    gen = torch.Generator().manual_seed(7)
    rois = torch.cat(
        [torch.randn(6, 3, generator=gen, dtype=torch.float64),
         torch.rand(6, 3, generator=gen, dtype=torch.float64) + 0.5,
         torch.rand(6, 1, generator=gen, dtype=torch.float64) * 6 - 3],
        dim=1,
    )
    roi = rois[2]
    u = torch.rand(40, 2, generator=gen, dtype=torch.float64) - 0.5
    faces = torch.cat(
        [torch.stack([torch.full_like(u[:, 0], s), u[:, 0], u[:, 1]], 1) for s in (-0.5, 0.5)]
        + [torch.stack([u[:, 0], torch.full_like(u[:, 0], s), u[:, 1]], 1) for s in (-0.5, 0.5)]
    ) * roi[3:6]  # (160, 3) local points on the four side faces
    c, s = math.cos(roi[6]), math.sin(roi[6])
    world = torch.stack(
        [faces[:, 0] * c - faces[:, 1] * s, faces[:, 0] * s + faces[:, 1] * c, faces[:, 2]], 1
    ) + roi[:3]
    pairs = roi_point_pairs(rois, world, (5, 6, 7))
    mine = pairs.roi_index == 2
    assert torch.equal(torch.sort(pairs.point_index[mine]).values, torch.arange(160))
    cell = torch.empty(160, 3, dtype=torch.long)
    cell[pairs.point_index[mine]] = pairs.cell[mine]
    assert (cell[:40, 0] == 0).all() and (cell[40:80, 0] == 4).all()
    assert (cell[80:120, 1] == 0).all() and (cell[120:, 1] == 5).all()
    check_against_reference(rois, world, torch.randn(160, 2, dtype=torch.float64), (5, 6, 7),
                            "max")


@pytest.mark.parametrize("mode", ["max", "avg"])
def test_one_point_in_many_overlapping_rois(mode):
    point = torch.tensor([[1.0, 2.0, 0.5]], dtype=torch.float64)
    headings = torch.linspace(-3.0, 3.0, 10, dtype=torch.float64)[:, None]
    offsets = torch.linspace(-0.3, 0.3, 10, dtype=torch.float64)[:, None]
    rois = torch.cat([point + offsets, torch.tensor([[3.9, 1.6, 1.56]]).double().expand(10, 3),
                      headings], dim=1)
    features = torch.tensor([[1.5, -2.0]], dtype=torch.float64, requires_grad=True)
    pooled, occupied = roiaware_pool3d(rois, point, features, 14, mode)
    assert occupied.flatten(1).sum(1).tolist() == [1] * 10
    torch.testing.assert_close(pooled[occupied], features.detach().expand(10, 2))
    assert pooled.detach().abs().sum().item() == pytest.approx(3.5 * 10)
    pooled.sum().backward()
    torch.testing.assert_close(features.grad, torch.full((1, 2), 10.0, dtype=torch.float64))
    check_against_reference(rois, point, features.detach(), 14, mode)


def test_max_ties_go_to_lowest_point_index():
    roi = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    points = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [0.1, 0.2, 0.2], [0.2, 0.2, 0.2]])
    features = torch.tensor([[1.0, 5.0], [3.0, 5.0], [3.0, 4.0], [3.0, 5.0]], requires_grad=True)
    points, features_p = points[[3, 0, 2, 1]], features[[3, 0, 2, 1]]  # shuffled point order
    pooled, occupied = roiaware_pool3d(roi, points, features_p, 1, "max")
    assert pooled.flatten().tolist() == [3.0, 5.0]
    pooled.sum().backward()
    # shuffled rows 0..3 are originals 3, 0, 2, 1: lowest shuffled index with the max wins
    assert features.grad.tolist() == [[0, 0], [0, 0], [0, 0], [1, 1]]


def test_nan_feature_is_the_max():
    roi = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    points = torch.zeros(3, 3)
    features = torch.tensor([[1.0], [float("nan")], [2.0]], requires_grad=True)
    pooled, _ = roiaware_pool3d(roi, points, features, 1, "max")
    assert torch.isnan(pooled).all()
    pooled.sum().backward()
    assert features.grad.flatten().tolist() == [0.0, 1.0, 0.0]


@pytest.mark.parametrize("device", DEVICES)
def test_axis_aligned_matches_dense_histogram(device):
    gen = torch.Generator().manual_seed(11)
    roi = torch.tensor([[3.0, -2.0, 0.5, 4.0, 2.0, 1.5, 0.0]], dtype=torch.float64)
    points = (torch.rand(3000, 3, generator=gen, dtype=torch.float64) - 0.5) * 1.3 * roi[0, 3:6]
    points = points + roi[0, :3]
    weights = torch.rand(3000, generator=gen, dtype=torch.float64)
    features = torch.stack([torch.ones_like(weights), weights], 1)
    out_size = (6, 5, 4)
    pooled, occupied = roiaware_pool3d(roi.to(device), points.to(device), features.to(device),
                                       out_size, "avg")
    lo, hi = roi[0, :3] - roi[0, 3:6] / 2, roi[0, :3] + roi[0, 3:6] / 2
    bins = [torch.linspace(lo[a], hi[a], out_size[a] + 1, dtype=torch.float64) for a in range(3)]
    count = torch.histogramdd(points, bins=bins).hist
    total = torch.histogramdd(points, bins=bins, weight=weights).hist
    assert torch.equal(occupied[0].cpu(), count > 0)
    assert count.sum() > 1000
    mean = torch.where(count > 0, total / count.clamp(min=1), 0)
    torch.testing.assert_close(pooled[0, ..., 1].cpu(), mean)
    torch.testing.assert_close(pooled[0, ..., 0].cpu(), (count > 0).double())


@pytest.mark.parametrize("mode", ["max", "avg"])
def test_gradcheck_float64(mode):
    rois, _, _ = random_scene(5, num_rois=3, dtype=torch.float64)
    gen = torch.Generator().manual_seed(5)
    rois[:, :3] = rois[0, :3] + 0.2 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    points = rois[0, :3] + (torch.rand(20, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.8
    distinct = torch.randperm(20 * 2, generator=gen).double().reshape(20, 2) * 0.01  # gaps >> eps
    features = distinct.requires_grad_(True)

    def fn(f):
        return roiaware_pool3d(rois, points, f, 2, mode).pooled

    out = roiaware_pool3d(rois, points, features, 2, mode)
    assert out.occupied.sum() >= 10  # several cells, most with several points
    assert len(roi_point_pairs(rois, points, 2).roi_index) > 2 * out.occupied.sum()
    assert torch.autograd.gradcheck(fn, (features,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", ["max", "avg"])
def test_empty_inputs_give_shaped_zeros(device, mode):
    rois, points, features = random_scene(0, dtype=torch.float32)
    rois, points, features = rois.to(device), points.to(device), features.to(device)
    out = roiaware_pool3d(rois[:0], points, features, (2, 3, 4), mode)
    assert isinstance(out, RoIPoolResult)
    assert out.pooled.shape == (0, 2, 3, 4, 3) and out.occupied.shape == (0, 2, 3, 4)
    f = features[:0].clone().requires_grad_(True)
    pooled, occupied = roiaware_pool3d(rois, points[:0], f, (2, 3, 4), mode)
    assert pooled.shape == (12, 2, 3, 4, 3) and not occupied.any() and not pooled.any()
    pooled.sum().backward()
    assert f.grad.shape == (0, 3)
    far = rois.clone()
    far[:, :3] += 1000.0  # RoIs with no point inside
    pooled, occupied = roiaware_pool3d(far, points, features, 2, mode)
    assert pooled.shape == (12, 2, 2, 2, 3) and not occupied.any() and not pooled.any()
    assert pooled.device == features.device and pooled.dtype == features.dtype


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("mode", ["max", "avg"])
def test_cuda_matches_cpu(mode):
    rois, points, features = random_scene(4, num_rois=30, num_points=3000, channels=8,
                                          dtype=torch.float32)
    cpu = roiaware_pool3d(rois, points, features, (7, 6, 5), mode)
    gpu = roiaware_pool3d(rois.cuda(), points.cuda(), features.cuda(), (7, 6, 5), mode)
    assert torch.equal(gpu.occupied.cpu(), cpu.occupied)
    torch.testing.assert_close(gpu.pooled.cpu(), cpu.pooled)


def test_membership_matches_geometry_points_in_boxes():
    geometry = pytest.importorskip("parta2.geometry")
    if not hasattr(geometry, "points_in_boxes_mask"):
        pytest.skip("parta2.geometry.points_in_boxes_mask not available yet")
    rois, points, _ = random_scene(6, num_points=2000)
    points = points + 1e-3  # off the lattice: the two inside tests may treat faces differently
    pairs = roi_point_pairs(rois, points, 4)
    mine = torch.zeros(rois.shape[0], points.shape[0], dtype=torch.bool)
    mine[pairs.roi_index, pairs.point_index] = True
    assert torch.equal(mine, geometry.points_in_boxes_mask(points, rois).cpu())


def test_input_dtype_mix_and_out_size_int():
    rois, points, features = random_scene(2, dtype=torch.float32)
    out32 = roiaware_pool3d(rois, points, features.double(), 3)
    assert out32.pooled.dtype == torch.float64 and out32.pooled.shape[1:4] == (3, 3, 3)
    check_against_reference(rois, points, features.double(), (3, 3, 3), "avg")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(rois=torch.zeros(3, 6)), "rois"),
        (dict(rois=torch.zeros(7)), "rois"),
        (dict(rois=torch.zeros(3, 7, dtype=torch.long)), "rois"),
        (dict(rois=torch.tensor([[0, 0, 0, 1, 1, float("nan"), 0]])), "rois"),
        (dict(rois=torch.tensor([[0, 0, float("inf"), 1, 1, 1, 0]])), "rois"),
        (dict(rois=torch.tensor([[0, 0, 0, 1, 0, 1, 0.0]])), "rois"),
        (dict(rois=torch.tensor([[0, 0, 0, 1, 1, -1, 0.0]])), "rois"),
        (dict(points=torch.zeros(5, 4)), "points"),
        (dict(points=np.zeros((5, 3))), "points"),
        (dict(features=torch.zeros(4, 2)), "features"),
        (dict(features=torch.zeros(5)), "features"),
        (dict(features=torch.zeros(5, 2, dtype=torch.long)), "features"),
        (dict(out_size=0), "out_size"),
        (dict(out_size=(2, 2)), "out_size"),
        (dict(out_size=(2, 2.0, 2)), "out_size"),
        (dict(out_size=True), "out_size"),
        (dict(mode="sum"), "mode"),
        (dict(max_points_per_voxel=0), "max_points_per_voxel"),
        (dict(max_points_per_voxel=2.5), "max_points_per_voxel"),
    ],
)
def test_bad_input_raises_value_error(kwargs, match):
    args = dict(
        rois=torch.tensor([[0.0, 0, 0, 1, 1, 1, 0]]),
        points=torch.zeros(5, 3),
        features=torch.zeros(5, 2),
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        roiaware_pool3d(**args)


def test_candidate_prefilter_scales_with_points_near_rois():
    from parta2.geometry import box_candidates

    gen = torch.Generator().manual_seed(9)
    points = torch.rand(20000, 3, generator=gen) * torch.tensor([70.0, 80.0, 4.0])
    rois = torch.cat([torch.rand(64, 3, generator=gen) * torch.tensor([70.0, 80.0, 4.0]),
                      torch.tensor([[3.9, 1.6, 1.56]]).expand(64, 3),
                      torch.rand(64, 1, generator=gen) * 6], dim=1)
    pt_idx, roi_idx = box_candidates(points, rois)
    inside = roi_point_pairs(rois, points, 2).roi_index.numel()
    assert inside > 0
    # BEV rectangles of the rotated boxes (z is left to the exact test), not R x N = 1.28 M
    assert roi_idx.numel() < 10 * inside < 0.01 * 64 * 20000
    # the candidates are a superset of the inside pairs
    cand = set(zip(roi_idx.tolist(), pt_idx.tolist()))
    pairs = roi_point_pairs(rois, points, 2)
    assert set(zip(pairs.roi_index.tolist(), pairs.point_index.tolist())) <= cand


@pytest.mark.parametrize("mode", ["max", "avg"])
def test_precomputed_pairs_give_the_same_pooling(mode):
    rois, points, features = random_scene(4)
    pairs = roi_point_pairs(rois, points, (4, 5, 3))
    direct = roiaware_pool3d(rois, points, features, (4, 5, 3), mode, max_points_per_voxel=3)
    shared = roiaware_pool3d(rois, points, features, (4, 5, 3), mode, max_points_per_voxel=3,
                             pairs=pairs)
    assert torch.equal(direct.occupied, shared.occupied)
    assert torch.equal(direct.pooled, shared.pooled)
    with pytest.raises(ValueError, match="pairs do not belong"):
        roiaware_pool3d(rois[:2], points, features, (4, 5, 3), mode, pairs=pairs)
    with pytest.raises(ValueError, match="pairs do not belong"):
        roiaware_pool3d(rois, points, features, (2, 2, 2), mode, pairs=pairs)
