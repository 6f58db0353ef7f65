"""Outputs and gradients are bitwise identical for 1 and 2 threads (spconv's CPU build is not:
its scatter races). Sizes are chosen so that a plain ``mm`` over all pairs *would* be split
across threads by MKL (reductions of > 800 rows / channels)."""

from __future__ import annotations

import pytest
import torch

from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
)


def _run(sp, threads, dtype, cin, cout):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if cin > 256:  # wide input: the forward GEMM reduction is split into in-order addmm's
        net = SparseSequential(SubMConv3d(cin, cout, 3, bias=True)).to(dtype)
    else:
        net = SparseSequential(
            SubMConv3d(cin, cout, 3, bias=True, indice_key="s1"),
            SparseConv3d(cout, cout, 3, 2, 1, indice_key="d1"),
            SparseInverseConv3d(cout, cout, 3, indice_key="d1", bias=True),
        ).to(dtype)
    # ~3600 sites, ~1250 pairs per neighbour offset
    x = sp.random_sparse((10, 32, 32), 1, 0.35, cin, dtype, seed=5)
    x.features.requires_grad_(True)
    out = net(x)
    pooled = SparseMaxPool3d(2)(out)
    r = torch.randn(out.features.shape, generator=torch.Generator().manual_seed(1)).to(dtype)
    loss = (out.features * r).sum() + pooled.features.sum()
    loss.backward()
    return [out.features.detach(), pooled.features.detach(), x.features.grad] + [
        p.grad for p in net.parameters()]


@pytest.mark.parametrize("dtype,cin,cout", [(torch.float32, 16, 48), (torch.float64, 32, 24),
                                            (torch.float32, 300, 16)])
def test_one_and_two_threads_bitwise_equal(sp, dtype, cin, cout):
    one = _run(sp, 1, dtype, cin, cout)
    two = _run(sp, 2, dtype, cin, cout)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


def test_weight_gradient_chunk_reduction_is_exact_in_float64(sp):
    """The chunked, in-order weight-gradient reduction equals a plain float64 sum closely."""
    x = sp.random_sparse((12, 20, 20), 1, 0.4, 8, seed=2)
    conv = SubMConv3d(8, 6, 3).double()
    out = conv(SparseTensor(x.features, x.indices, x.spatial_shape, 1))
    out.features.sum().backward()
    w = conv.weight.detach().clone().requires_grad_(True)
    ref = torch.nn.functional.conv3d(x.dense(), sp.conv3d_weight(w), padding=1)
    sp.site_values(ref, x.indices).sum().backward()
    torch.testing.assert_close(conv.weight.grad, w.grad, rtol=1e-12, atol=1e-11)


def test_forward_halves_and_gradients_side_by_side_bitwise(sp, monkeypatch):
    """Small row groups, so every forward sums two halves: 1 thread, 2 threads side by side
    and 2 threads one block after the other give the same bits."""
    import parta2.sparse.functional as functional
    from parta2 import intra_op

    monkeypatch.setattr(functional, "GROUP_ELEMENTS", 1 << 14)
    cuts = []
    real_cut = functional._halving_cut

    def spy(groups, centre_rows):
        cut = real_cut(groups, centre_rows)
        cuts.append((cut, len(groups)))
        return cut

    monkeypatch.setattr(functional, "_halving_cut", spy)
    one = _run(sp, 1, torch.float32, 16, 48)
    two = _run(sp, 2, torch.float32, 16, 48)
    monkeypatch.setattr(intra_op, "SIDE_BY_SIDE", False)
    serial = _run(sp, 2, torch.float32, 16, 48)
    assert cuts and all(0 < cut < n for cut, n in cuts)
    for a, b, c in zip(one, two, serial):
        assert torch.equal(a, b) and torch.equal(a, c)
