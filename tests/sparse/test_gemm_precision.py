"""bfloat16 GEMMs of the torch engine (``gemm_precision``): bf16 operands, float32 sums.

Checked against dense float64 ``conv3d`` references: the bf16 results are close (bf16 keeps
8 significant bits, so ~0.4 % per product) but not float32-exact (so the bf16 path really
ran), and the policy switch picks what it says."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from parta2.model.builder import build_model
from parta2.model.config import ModelConfig
from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    set_gemm_precision,
)
from parta2.sparse import backend as sparse_backend
from parta2.sparse.functional import sparse_conv
from parta2.sparse.rulebook import subm_rulebook


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm())


def _subm_case(sp, cin, cout, seed=3):
    x = sp.random_sparse((8, 24, 24), 2, 0.3, cin, torch.float32, seed=seed)
    torch.manual_seed(seed)
    conv = SubMConv3d(cin, cout, 3, bias=True)
    with torch.no_grad():
        conv.bias.normal_()
    return x, conv


@pytest.mark.parametrize("cin,cout", [(16, 32), (300, 8)])  # 300: split reductions
def test_bf16_subm_matches_dense_reference(sp, cin, cout):
    x, conv = _subm_case(sp, cin, cout)
    conv.gemm_precision = "bfloat16"
    feats = x.features.clone().requires_grad_(True)
    out = conv(SparseTensor(feats, x.indices, x.spatial_shape, x.batch_size))
    r = torch.randn(out.features.shape, generator=torch.Generator().manual_seed(1))
    (out.features * r).sum().backward()
    assert out.features.dtype == torch.float32 and feats.grad.dtype == torch.float32

    w = conv.weight.detach().double().requires_grad_(True)
    b = conv.bias.detach().double().requires_grad_(True)
    dense = x.replace_feature(feats.detach().double()).dense().requires_grad_(True)
    ref = F.conv3d(dense, sp.conv3d_weight(w), b, padding=1)
    ref_sites = sp.site_values(ref, x.indices)
    (ref_sites * r.double()).sum().backward()
    ref_dx = sp.site_values(dense.grad, x.indices)

    for got, want in ((out.features, ref_sites), (feats.grad, ref_dx),
                      (conv.weight.grad, w.grad)):
        err = _rel(got, want)
        assert 1e-6 < err < 1e-2, err  # bf16-close, and not the float32 path
    # the bias gradient is a float32 sum of the output gradient: no bf16 in it
    torch.testing.assert_close(conv.bias.grad.double(), b.grad, rtol=1e-5, atol=1e-4)


def test_bf16_strided_and_inverse_match_float32(sp):
    torch.manual_seed(0)
    net = SparseSequential(
        SparseConv3d(8, 16, 3, 2, 1, indice_key="d"),
        SparseInverseConv3d(16, 8, 3, indice_key="d"),
    )
    x = sp.random_sparse((10, 20, 20), 1, 0.3, 8, torch.float32, seed=4)
    ref = net(x).features
    set_gemm_precision(net, "bfloat16")
    got = net(SparseTensor(x.features, x.indices, x.spatial_shape, 1)).features
    assert 1e-6 < _rel(got, ref) < 1e-2


def test_bf16_is_thread_count_independent(sp):
    def run(threads):
        torch.set_num_threads(threads)
        x, conv = _subm_case(sp, 32, 32)
        conv.gemm_precision = "bfloat16"
        feats = x.features.clone().requires_grad_(True)
        out = conv(SparseTensor(feats, x.indices, x.spatial_shape, x.batch_size))
        out.features.square().sum().backward()
        return out.features.detach(), feats.grad, conv.weight.grad

    for a, b in zip(run(1), run(2)):
        assert torch.equal(a, b)


def test_float64_features_ignore_bf16(sp):
    x = sp.random_sparse((6, 12, 12), 1, 0.4, 4, torch.float64, seed=1)
    rb = subm_rulebook(x, (3, 3, 3))
    w = torch.randn(5, 3, 3, 3, 4, dtype=torch.float64)
    torch.testing.assert_close(sparse_conv(x.features, w, None, rb, torch.bfloat16),
                               sparse_conv(x.features, w, None, rb), rtol=0, atol=0)
    with pytest.raises(ValueError, match="gemm_dtype"):
        sparse_conv(x.features, w, None, rb, torch.float16)


def test_precision_policy(monkeypatch):
    f = torch.zeros(2, 3)
    assert sparse_backend.gemm_dtype("float32", f) is None
    assert sparse_backend.gemm_dtype("bfloat16", f) is torch.bfloat16
    monkeypatch.setattr(sparse_backend, "_native_bf16", lambda: True)
    assert sparse_backend.gemm_dtype("auto", f) is torch.bfloat16
    monkeypatch.setattr(sparse_backend, "_native_bf16", lambda: False)
    assert sparse_backend.gemm_dtype("auto", f) is None
    with pytest.raises(ValueError, match="gemm precision"):
        sparse_backend.gemm_dtype("fp8", f)
    with pytest.raises(ValueError, match="gemm precision"):
        set_gemm_precision(torch.nn.Linear(2, 2), "half")


def test_model_config_sets_every_sparse_conv():
    cfg = ModelConfig(sparse_gemm="auto")
    model = build_model(cfg, ["Car"])
    convs = [m for m in model.modules() if hasattr(m, "gemm_precision")]
    assert len(convs) > 20 and all(m.gemm_precision == "auto" for m in convs)
    assert all(m.gemm_precision == "float32" for m in build_model(ModelConfig(), ["Car"]).modules()
               if hasattr(m, "gemm_precision"))
    with pytest.raises(ValueError, match="sparse_gemm"):
        ModelConfig(sparse_gemm="bf16")


@pytest.mark.parametrize("precision", ["bfloat16", "float32"])
def test_convolution_threads(sp, monkeypatch, precision):
    """On 2 threads (the tests' count): the forward of a one-group rulebook runs its GEMMs on
    BF16_THREADS (1) threads with bf16 operands, on torch's 2 with float32 ones; the
    backward runs the input and the weight gradient side by side, one thread each, in two
    Python threads; torch's count is back afterwards."""
    import threading

    import parta2.sparse.functional as functional

    seen: list[tuple[int, int]] = []
    real = functional._bmm

    def spy(*args, **kwargs):
        seen.append((torch.get_num_threads(), threading.get_ident()))
        return real(*args, **kwargs)

    monkeypatch.setattr(functional, "_bmm", spy)
    x, conv = _subm_case(sp, 16, 32)
    conv.bias = None  # the bias gradient is one more GEMM, after the blocks
    conv.gemm_precision = precision
    feats = x.features.clone().requires_grad_(True)
    out = conv(x.replace_feature(feats))
    forward, seen[:] = list(seen), []
    out.features.sum().backward()
    assert torch.get_num_threads() == 2
    assert forward and {n for n, _ in forward} == {1 if precision == "bfloat16" else 2}
    assert {n for n, _ in seen} == {1} and len({ident for _, ident in seen}) == 2
