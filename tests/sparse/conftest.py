"""Shared helpers for tests/sparse: random sparse volumes and dense references."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from parta2.sparse import SparseTensor


@pytest.fixture(autouse=True)
def two_threads():
    """Every sparse test runs with 2 intra-op threads (the engine must not depend on it)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


def random_sparse(shape, batch_size, occupancy, channels, dtype=torch.float64, seed=0,
                  index_dtype=torch.int32, shuffle=True) -> SparseTensor:
    """Uniformly random active sites (at least one) with N(0, 1) features.

    ``shuffle``: site rows in random order (else sorted by (b, z, y, x))."""
    g = torch.Generator().manual_seed(seed)
    d, h, w = shape
    total = batch_size * d * h * w
    n = max(1, int(round(occupancy * total)))
    flat = torch.randperm(total, generator=g)[:n]
    if not shuffle:
        flat = flat.sort().values
    b, rem = flat // (d * h * w), flat % (d * h * w)
    z, y, x = rem // (h * w), (rem // w) % h, rem % w
    indices = torch.stack([b, z, y, x], 1).to(index_dtype)
    feats = torch.randn(n, channels, generator=g, dtype=torch.float64).to(dtype)
    return SparseTensor(feats, indices, shape, batch_size)


def site_values(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """(B, C, D, H, W) read at (N, 4) sites -> (N, C)."""
    i = indices.long()
    return dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]]


def occupancy(x: SparseTensor) -> torch.Tensor:
    """(B, 1, D, H, W) float64 mask of the active sites."""
    m = torch.zeros(x.batch_size, 1, *x.spatial_shape, dtype=torch.float64)
    i = x.indices.long()
    m[i[:, 0], 0, i[:, 1], i[:, 2], i[:, 3]] = 1.0
    return m


def dense_active_sites(x: SparseTensor, kernel, stride, padding) -> torch.Tensor:
    """(M, 4) int64 sites of the dense receptive field of x's active sites, sorted."""
    ones = torch.ones(1, 1, *kernel, dtype=torch.float64)
    cover = F.conv3d(occupancy(x), ones, stride=stride, padding=padding)
    return (cover[:, 0] > 0).nonzero()


def conv3d_weight(weight: torch.Tensor) -> torch.Tensor:
    """parta2 (Cout, kz, ky, kx, Cin) -> F.conv3d (Cout, Cin, kz, ky, kx)."""
    return weight.permute(0, 4, 1, 2, 3)


def tolerance(dtype: torch.dtype) -> dict:
    return {torch.float64: dict(rtol=1e-10, atol=1e-10),
            torch.float32: dict(rtol=1e-4, atol=1e-4)}[dtype]


class Helpers:
    """The helpers above, as a fixture (tests import nothing from conftest)."""

    random_sparse = staticmethod(random_sparse)
    site_values = staticmethod(site_values)
    occupancy = staticmethod(occupancy)
    dense_active_sites = staticmethod(dense_active_sites)
    conv3d_weight = staticmethod(conv3d_weight)
    tolerance = staticmethod(tolerance)


@pytest.fixture
def sp() -> Helpers:
    return Helpers()
