"""The gather engine (parta2.sparse.gather) against the torch engine and a brute-force search."""

from __future__ import annotations

import pytest
import torch

from parta2 import sparse as sp
from parta2.sparse import gather


def _sites(n: int, shape, batch: int, gen: torch.Generator) -> torch.Tensor:
    d, h, w = shape
    keys = torch.randperm(batch * d * h * w, generator=gen)[:n]
    b, r = keys // (d * h * w), keys % (d * h * w)
    return torch.stack([b, r // (h * w), (r // w) % h, r % w], 1).int()


def _net() -> sp.SparseSequential:
    return sp.SparseSequential(
        sp.SubMConv3d(4, 8, 3, indice_key="a", bias=True), torch.nn.ReLU(),
        sp.SubMConv3d(8, 8, 3, indice_key="a"),
        sp.SparseConv3d(8, 16, 3, stride=2, padding=1, indice_key="d"),
        sp.SubMConv3d(16, 16, (1, 3, 3), indice_key="b"),
        sp.SparseConv3d(16, 16, (3, 1, 1), stride=(2, 1, 1), padding=0, indice_key="e"),
        sp.SparseInverseConv3d(16, 16, (3, 1, 1), indice_key="e"),
        sp.SparseInverseConv3d(16, 8, 3, indice_key="d"),
        sp.SparseMaxPool3d(2, 2),
        sp.SparseConv3d(8, 4, 2, stride=1, padding=0),
    )


@pytest.mark.parametrize("dense", [True, False], ids=["dense-table", "sorted-search"])
@pytest.mark.parametrize("n", [1, 40, 600])
def test_gather_engine_equals_torch_engine(n, dense, monkeypatch):
    if not dense:
        monkeypatch.setattr(gather, "DENSE_CELLS", 0)
    gen = torch.Generator().manual_seed(n)
    shape, batch = (9, 20, 22), 2
    idx = _sites(n, shape, batch, gen)
    feats = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    torch.manual_seed(0)
    net = _net().double()
    ref = net(sp.SparseTensor(feats, idx, shape, batch))
    with sp.use_backend("gather"):
        out = net(sp.SparseTensor(feats, idx, shape, batch))
    assert out.spatial_shape == ref.spatial_shape
    assert torch.equal(out.indices, ref.indices)
    torch.testing.assert_close(out.features, ref.features, rtol=1e-10, atol=1e-12)


def test_gather_engine_keeps_gradients():
    gen = torch.Generator().manual_seed(3)
    idx = _sites(50, (5, 6, 7), 1, gen)
    feats = torch.randn(50, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    conv = sp.SubMConv3d(4, 3, 3).double()
    with sp.use_backend("gather"):
        y = conv(sp.SparseTensor(feats, idx, (5, 6, 7), 1)).features
    (g_gather,) = torch.autograd.grad(y.square().sum(), feats)
    y = conv(sp.SparseTensor(feats, idx, (5, 6, 7), 1)).features
    (g_torch,) = torch.autograd.grad(y.square().sum(), feats)
    torch.testing.assert_close(g_gather, g_torch)


@pytest.mark.parametrize("seed", range(5))
def test_lookup_is_searchsorted(seed):
    gen = torch.Generator().manual_seed(seed)
    n = int(torch.randint(0, 30, (1,), generator=gen))
    keys = torch.randperm(60, generator=gen)[:n]
    sorted_keys, order = torch.sort(keys)
    query = torch.randint(-3, 64, (7, 5), generator=gen)  # duplicates and negatives
    rows = gather.lookup(sorted_keys, order, query)
    expect = torch.full_like(query, n)
    for i, k in enumerate(keys.tolist()):
        expect[query == k] = i
    expect[query < 0] = n
    assert torch.equal(rows, expect)
    dense = gather.SiteIndex(keys, 64).find(query)
    assert torch.equal(dense, expect)


def test_inverse_needs_its_convolution():
    x = sp.SparseTensor(torch.randn(3, 4), torch.tensor([[0, 0, 0, 0], [0, 1, 1, 1],
                                                           [0, 2, 2, 2]]).int(), (4, 4, 4), 1)
    with sp.use_backend("gather"), pytest.raises(ValueError, match="needs the SparseConv3d"):
        sp.SparseInverseConv3d(4, 4, 3, indice_key="nope")(x)
