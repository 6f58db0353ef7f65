"""Sparse modules against dense torch references: forward, input and weight gradients.

SubMConv3d      = F.conv3d (padding kernel // 2) of the masked volume, read at the input sites.
SparseConv3d    = F.conv3d read at the dense receptive field of the active inputs.
SparseInverseConv3d = F.conv_transpose3d read at the paired convolution's input sites.
SparseMaxPool3d = F.max_pool3d of the volume with -inf at empty sites.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseTensor,
    SubMConv3d,
)

DTYPES = [torch.float64, torch.float32]

SUBM_CASES = [
    # shape, batch, occupancy, kernel, cin, cout, bias
    ((5, 6, 7), 1, 0.3, 3, 3, 4, False),
    ((4, 9, 5), 2, 0.1, 3, 2, 3, True),
    ((6, 5, 4), 1, 0.9, 3, 4, 2, False),
    ((7, 7, 7), 3, 0.05, 5, 2, 2, True),
    ((5, 6, 7), 1, 0.3, 1, 3, 5, True),
    ((5, 6, 7), 2, 0.3, 2, 3, 2, False),
    ((6, 8, 5), 1, 0.4, (3, 1, 5), 2, 3, True),
    ((3, 10, 9), 2, 0.2, (1, 3, 3), 3, 2, False),
    ((9, 9, 9), 1, 0.02, 3, 2, 2, False),  # isolated sites: centre offset only
]

CONV_CASES = [
    # shape, batch, occupancy, kernel, stride, padding
    ((7, 8, 9), 1, 0.2, 3, 2, 1),
    ((7, 8, 9), 2, 0.3, 2, 2, 0),
    ((6, 6, 6), 1, 0.5, 3, 1, 0),
    ((6, 6, 6), 1, 0.5, 3, 1, 1),
    ((9, 7, 8), 2, 0.1, 5, 3, 2),
    ((11, 9, 8), 1, 0.2, (3, 1, 1), (2, 1, 1), 0),  # OpenPCDet conv_out
    ((7, 9, 9), 1, 0.2, 3, 2, (0, 1, 1)),  # OpenPCDet conv4
    ((8, 6, 7), 1, 0.3, 1, 2, 0),
    ((6, 7, 8), 3, 0.15, (2, 3, 1), (1, 2, 3), (1, 0, 0)),
]

POOL_CASES = [
    # shape, batch, occupancy, kernel, stride, padding
    ((6, 6, 6), 1, 0.3, 2, None, 0),
    ((7, 8, 9), 2, 0.2, 3, 2, 1),
    ((5, 6, 7), 1, 0.5, (2, 1, 2), (2, 1, 2), 0),
    ((6, 6, 6), 1, 0.4, 3, 1, 1),
    ((14, 14, 14), 2, 0.1, 2, 2, 0),  # stage-II RoI grid 14^3 -> 7^3
]


def _grads(loss, tensors):
    return torch.autograd.grad(loss, [t for t in tensors if t is not None])


def _check_grads(out_sparse, out_ref, params, dtype, seed=1):
    g = torch.randn(out_ref.shape, generator=torch.Generator().manual_seed(seed),
                    dtype=torch.float64).to(dtype)
    got = _grads((out_sparse * g).sum(), params)
    want = _grads((out_ref * g).sum(), params)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, **_tol(dtype))


def _tol(dtype):
    return {torch.float64: dict(rtol=1e-10, atol=1e-10),
            torch.float32: dict(rtol=1e-4, atol=1e-4)}[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape,batch,occ,kernel,cin,cout,bias", SUBM_CASES)
def test_subm_matches_dense_conv(sp, dtype, shape, batch, occ, kernel, cin, cout, bias):
    x = sp.random_sparse(shape, batch, occ, cin, dtype, seed=hash((shape, kernel)) % 1000)
    x.features.requires_grad_(True)
    conv = SubMConv3d(cin, cout, kernel, bias=bias).to(dtype)
    out = conv(x)
    assert out.indices is x.indices and out.spatial_shape == x.spatial_shape
    k = conv.kernel_size
    ref_dense = F.conv3d(x.dense(), sp.conv3d_weight(conv.weight), conv.bias,
                         padding=tuple(s // 2 for s in k))
    ref = sp.site_values(ref_dense, x.indices)
    torch.testing.assert_close(out.features, ref, **_tol(dtype))
    _check_grads(out.features, ref, [x.features, conv.weight, conv.bias], dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape,batch,occ,kernel,stride,padding", CONV_CASES)
def test_sparse_conv_and_inverse_match_dense(sp, dtype, shape, batch, occ, kernel, stride,
                                             padding):
    x = sp.random_sparse(shape, batch, occ, 3, dtype, seed=hash((shape, stride)) % 1000)
    x.features.requires_grad_(True)
    conv = SparseConv3d(3, 4, kernel, stride, padding, bias=True, indice_key="down").to(dtype)
    out = conv(x)
    k, s, p = conv.kernel_size, conv.stride, conv.padding
    ref_dense = F.conv3d(x.dense(), sp.conv3d_weight(conv.weight), conv.bias, stride=s, padding=p)
    assert out.spatial_shape == tuple(ref_dense.shape[2:])
    # active output sites = the dense receptive field of the active inputs (sorted)
    torch.testing.assert_close(out.indices.long(), sp.dense_active_sites(x, k, s, p), rtol=0,
                               atol=0)
    assert out.indices.dtype == x.indices.dtype
    ref = sp.site_values(ref_dense, out.indices)
    torch.testing.assert_close(out.features, ref, **_tol(dtype))
    _check_grads(out.features, ref, [x.features, conv.weight, conv.bias], dtype)

    # inverse: conv_transpose3d read at the input sites, same index tensor and order
    y = out.replace_feature(out.features.detach().requires_grad_(True))
    inv = SparseInverseConv3d(4, 2, kernel, indice_key="down", bias=True).to(dtype)
    back = inv(y)
    assert back.indices is x.indices and back.spatial_shape == x.spatial_shape
    full = [(o - 1) * st - 2 * pd + kk for o, st, pd, kk in zip(out.spatial_shape, s, p, k)]
    out_pad = [size - f for size, f in zip(shape, full)]
    ref_t = F.conv_transpose3d(y.dense(), inv.weight.permute(4, 0, 1, 2, 3), inv.bias, stride=s,
                               padding=p, output_padding=out_pad)
    ref_inv = sp.site_values(ref_t, x.indices)
    torch.testing.assert_close(back.features, ref_inv, **_tol(dtype))
    _check_grads(back.features, ref_inv, [y.features, inv.weight, inv.bias], dtype, seed=2)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape,batch,occ,kernel,stride,padding", POOL_CASES)
def test_max_pool_matches_dense(sp, dtype, shape, batch, occ, kernel, stride, padding):
    x = sp.random_sparse(shape, batch, occ, 3, dtype, seed=7)
    x.features.requires_grad_(True)
    pool = SparseMaxPool3d(kernel, stride, padding)
    out = pool(x)
    k, s, p = pool.kernel_size, pool.stride, pool.padding
    mask = sp.occupancy(x).bool().expand(-1, 3, -1, -1, -1)
    vol = torch.where(mask, x.dense(), torch.tensor(float("-inf"), dtype=dtype))
    ref_dense = F.max_pool3d(vol, k, s, p)
    active = torch.isfinite(ref_dense[:, 0]).nonzero()
    torch.testing.assert_close(out.indices.long(), active, rtol=0, atol=0)
    torch.testing.assert_close(out.indices.long(), sp.dense_active_sites(x, k, s, p), rtol=0,
                               atol=0)
    ref = sp.site_values(ref_dense, out.indices)
    torch.testing.assert_close(out.features, ref, **_tol(dtype))
    _check_grads(out.features, ref, [x.features], dtype)


@pytest.mark.parametrize("index_dtype", [torch.int32, torch.int64])
def test_unsorted_sites_and_index_dtype(sp, index_dtype):
    """Row order of the input does not matter; SubM keeps it, strided outputs are sorted."""
    x = sp.random_sparse((6, 7, 8), 2, 0.25, 3, seed=3, index_dtype=index_dtype, shuffle=True)
    perm = torch.randperm(x.features.shape[0], generator=torch.Generator().manual_seed(0))
    y = SparseTensor(x.features[perm], x.indices[perm], x.spatial_shape, x.batch_size)
    conv = SubMConv3d(3, 4, 3).double()
    torch.testing.assert_close(conv(y).features, conv(x).features[perm], rtol=0, atol=1e-12)
    down = SparseConv3d(3, 4, 3, 2, 1).double()
    a, b = down(x), down(y)
    assert torch.equal(a.indices, b.indices) and a.indices.dtype == index_dtype
    torch.testing.assert_close(a.features, b.features, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["subm", "conv", "inverse", "pool"])
def test_gradcheck(sp, kind):
    """torch.autograd.gradcheck of the hand-written backward passes (float64). The rulebooks are
    cached through indice_key, so the numerical Jacobian re-runs only the kernels."""
    x = sp.random_sparse((4, 5, 4), 1, 0.4, 2, seed=11)
    feats = x.features.clone().requires_grad_(True)
    if kind == "subm":
        m = SubMConv3d(2, 2, 3, bias=True, indice_key="s").double()
        params, y = (feats, m.weight, m.bias), x
    elif kind == "conv":
        m = SparseConv3d(2, 2, 3, 2, 1, bias=True, indice_key="d").double()
        params, y = (feats, m.weight, m.bias), x
    elif kind == "inverse":
        y = SparseConv3d(2, 2, 2, 2, 0, indice_key="k").double()(x)
        m = SparseInverseConv3d(2, 2, 2, indice_key="k", bias=True).double()
        feats = y.features.detach().clone().requires_grad_(True)
        params = (feats, m.weight, m.bias)
    else:
        m = SparseMaxPool3d(2, indice_key="p")
        params, y = (feats,), x

    def fn(f, *weights):
        return m(y.replace_feature(f)).features

    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-7, fast_mode=True)



@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # `sp` is stateless
@given(
    shape=st.tuples(st.integers(2, 7), st.integers(2, 7), st.integers(2, 7)),
    kernel=st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3)),
    stride=st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3)),
    pad_frac=st.floats(0, 1),
    occupancy=st.floats(0.01, 0.9),
    batch=st.integers(1, 2),
    seed=st.integers(0, 10_000),
)
def test_sparse_conv_random_geometry(sp, shape, kernel, stride, pad_frac, occupancy, batch,
                                     seed):
    """Any kernel / stride / padding combination (kernel < stride too) matches F.conv3d."""
    padding = tuple(int(pad_frac * (k - 1) + 0.5) if k > 1 else 0 for k in kernel)
    padding = tuple(min(p, k // 2) for p, k in zip(padding, kernel))
    if any(s + 2 * p < k for s, p, k in zip(shape, padding, kernel)):
        return  # no output
    x = sp.random_sparse(shape, batch, occupancy, 2, seed=seed)
    conv = SparseConv3d(2, 3, kernel, stride, padding, indice_key="r").double()
    out = conv(x)
    ref = F.conv3d(x.dense(), sp.conv3d_weight(conv.weight), stride=stride, padding=padding)
    torch.testing.assert_close(out.indices.long(), sp.dense_active_sites(x, kernel, stride,
                                                                          padding), rtol=0, atol=0)
    torch.testing.assert_close(out.features, sp.site_values(ref, out.indices), rtol=1e-10,
                               atol=1e-10)
    back = SparseInverseConv3d(3, 2, kernel, indice_key="r").double()(out)
    assert back.indices is x.indices and back.features.shape == (x.features.shape[0], 2)
