"""The spconv backend against the torch backend (same weights).

spconv is optional (not a parta2 dependency); these tests skip without it. On the CPU,
spconv runs forward only and only single-threaded (its CPU backward needs CUDA and its CPU
scatter races with more threads) and has no bias, so the CPU checks force it onto CPU tensors
through the ``allow_spconv_cpu`` test hook with 1 thread and bias-free layers. The CUDA checks
(forward, backward, bias) run where CUDA is present.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

import parta2.sparse.backend as backend
from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    spconv_available,
    use_backend,
)

needs_spconv = pytest.mark.skipif(not spconv_available(), reason="spconv not installed")


def _net(bias=True):
    torch.manual_seed(0)
    return SparseSequential(
        SubMConv3d(3, 8, 3, bias=bias, indice_key="s1"), nn.ReLU(),
        SubMConv3d(8, 8, 3, indice_key="s1"),
        SparseConv3d(8, 16, 3, 2, 1, indice_key="d1"),
        SubMConv3d(16, 16, (3, 1, 3), indice_key="s2"),
        SparseConv3d(16, 16, (3, 1, 1), (2, 1, 1), 0, indice_key="d2"),
        SparseInverseConv3d(16, 16, (3, 1, 1), indice_key="d2"),
        SparseInverseConv3d(16, 4, 3, indice_key="d1", bias=bias),
    )


def _by_site(x: SparseTensor) -> torch.Tensor:
    """Features sorted by (b, z, y, x) (spconv orders strided outputs differently)."""
    i = x.indices.long()
    d, h, w = x.spatial_shape
    key = ((i[:, 0] * d + i[:, 1]) * h + i[:, 2]) * w + i[:, 3]
    return x.features[key.argsort()]


def test_backend_switch_defaults_and_validation(sp):
    assert backend.get_backend() == "torch"
    with use_backend("spconv"):
        assert backend.get_backend() == "spconv"
        # CPU tensors always take the torch engine (without the test hook)
        x = sp.random_sparse((4, 4, 4), 1, 0.3, 3, torch.float32)
        assert backend.resolve(None, x.features) == "torch"
    assert backend.get_backend() == "torch"
    with pytest.raises(ValueError):
        backend.set_backend("cuda")


@needs_spconv
def test_spconv_cpu_forward_agrees(sp, monkeypatch):
    monkeypatch.setattr(backend, "allow_spconv_cpu", True)
    torch.set_num_threads(1)
    net = _net(bias=False).double()  # spconv's CPU build has no bias
    x = sp.random_sparse((9, 10, 11), 2, 0.15, 3, torch.float64, seed=3)
    with torch.no_grad():
        ours = net(x)
        with use_backend("spconv"):
            theirs = net(SparseTensor(x.features, x.indices, x.spatial_shape, x.batch_size))
    assert torch.equal(theirs.indices, x.indices.to(theirs.indices.dtype))
    torch.testing.assert_close(theirs.features, ours.features, rtol=1e-10, atol=1e-10)
    # strided outputs: same site set, features agree site by site
    down = net[3]
    with torch.no_grad():
        a = down(net[:3](x))
        with use_backend("spconv"):
            b = down(net[:3](SparseTensor(x.features, x.indices, x.spatial_shape, 2)))
    torch.testing.assert_close(_by_site(b), _by_site(a), rtol=1e-10, atol=1e-10)


@needs_spconv
def test_spconv_max_pool_clamps_at_zero(sp):
    """Why SparseMaxPool3d never delegates to spconv: spconv's pool starts from zeros."""
    import spconv.pytorch as spc

    torch.set_num_threads(1)
    x = sp.random_sparse((6, 7, 8), 2, 0.3, 3, torch.float64, seed=6)
    with torch.no_grad():
        ours = SparseMaxPool3d(2)(x)
        theirs = spc.SparseMaxPool3d(2)(spc.SparseConvTensor(x.features, x.indices,
                                                             list(x.spatial_shape), 2))
    t = SparseTensor(theirs.features, theirs.indices, theirs.spatial_shape, 2)
    torch.testing.assert_close(_by_site(t), _by_site(ours).clamp(min=0), rtol=0, atol=0)
    with use_backend("spconv"):
        assert torch.equal(SparseMaxPool3d(2)(x).features, ours.features)


@needs_spconv
def test_spconv_state_dict_loads_unchanged(sp):
    """A spconv 2.x model's state dict loads into the parta2 twin and gives its outputs."""
    import spconv.pytorch as spc

    torch.set_num_threads(1)
    torch.manual_seed(1)
    theirs = spc.SparseSequential(
        spc.SubMConv3d(3, 8, 3, bias=False, indice_key="s"), nn.BatchNorm1d(8), nn.ReLU(),
        spc.SparseConv3d(8, 4, 3, 2, 1, bias=False, indice_key="d"),
        spc.SparseInverseConv3d(4, 2, 3, indice_key="d", bias=False),
    ).double().eval()
    ours = SparseSequential(
        SubMConv3d(3, 8, 3, indice_key="s"), nn.BatchNorm1d(8), nn.ReLU(),
        SparseConv3d(8, 4, 3, 2, 1, indice_key="d"),
        SparseInverseConv3d(4, 2, 3, indice_key="d"),
    ).double().eval()
    ours.load_state_dict(theirs.state_dict())
    x = sp.random_sparse((6, 7, 8), 1, 0.3, 3, torch.float64, seed=4)
    with torch.no_grad():
        a = ours(x)
        b = theirs(spc.SparseConvTensor(x.features, x.indices, list(x.spatial_shape), 1))
    assert torch.equal(b.indices, x.indices)
    torch.testing.assert_close(a.features, b.features, rtol=1e-10, atol=1e-10)


@needs_spconv
@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_backends_agree_forward_and_backward(sp):
    net = _net().cuda()
    x = sp.random_sparse((9, 10, 11), 2, 0.15, 3, torch.float32, seed=5)
    x = SparseTensor(x.features.cuda(), x.indices.cuda(), x.spatial_shape, 2)
    results = []
    for name in ("torch", "spconv"):
        net.zero_grad()
        f = x.features.clone().requires_grad_(True)
        with use_backend(name):
            out = net(SparseTensor(f, x.indices, x.spatial_shape, 2))
        r = torch.randn(out.features.shape, generator=torch.Generator().manual_seed(0)).cuda()
        (out.features * r).sum().backward()
        results.append([out.features.detach(), f.grad] + [p.grad.clone() for p in net.parameters()])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
