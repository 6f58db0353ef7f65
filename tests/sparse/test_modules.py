"""SparseTensor, module API, rulebook caching, SparseSequential, dtypes and error cases."""

from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from torch import nn

from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
)
from parta2.sparse.rulebook import MAX_CHUNK, subm_rulebook


def test_sparse_tensor_dense_and_replace_feature(sp):
    x = sp.random_sparse((3, 4, 5), 2, 0.3, 3, torch.float32, seed=1)
    d = x.dense()
    assert d.shape == (2, 3, 3, 4, 5)
    torch.testing.assert_close(sp.site_values(d, x.indices), x.features)
    assert d.sum().item() == pytest.approx(x.features.sum().item(), rel=1e-5)
    assert x.dense(channels_first=False).shape == (2, 3, 4, 5, 3)
    y = x.replace_feature(x.features * 2)
    assert y.indices is x.indices and y.indice_dict is x.indice_dict
    back = SparseTensor.from_dense(d)
    assert back.features.shape == x.features.shape and back.spatial_shape == (3, 4, 5)
    with pytest.raises(ValueError):
        x.replace_feature(x.features[:-1])


def test_sparse_tensor_validation():
    f = torch.zeros(2, 3)
    with pytest.raises(ValueError):
        SparseTensor(f, torch.zeros(2, 3, dtype=torch.int32), (2, 2, 2), 1)
    with pytest.raises(ValueError):
        SparseTensor(f, torch.zeros(3, 4, dtype=torch.int32), (2, 2, 2), 1)
    with pytest.raises(TypeError):
        SparseTensor(f, torch.zeros(2, 4), (2, 2, 2), 1)
    with pytest.raises(ValueError):
        SparseTensor(f, torch.zeros(2, 4, dtype=torch.int32), (2, 2), 1)
    dup = SparseTensor(f, torch.zeros(2, 4, dtype=torch.int32), (2, 2, 2), 1)
    with pytest.raises(ValueError, match="duplicate"):
        SubMConv3d(3, 3, 3)(dup)
    out_of_range = SparseTensor(f, torch.tensor([[0, 0, 0, 0], [0, 0, 2, 0]], dtype=torch.int32),
                                (2, 2, 2), 1)
    with pytest.raises(ValueError, match="out of range"):
        SubMConv3d(3, 3, 3)(out_of_range)
    bad_batch = SparseTensor(f, torch.tensor([[0, 0, 0, 0], [1, 0, 1, 0]], dtype=torch.int32),
                             (2, 2, 2), 1)
    with pytest.raises(ValueError, match="out of range"):
        SparseConv3d(3, 3, 2, 2)(bad_batch)


def test_constructor_arguments_like_spconv():
    conv = SubMConv3d(4, 16, 3, padding=1, bias=False, indice_key="subm1")
    assert conv.weight.shape == (16, 3, 3, 3, 4) and conv.bias is None
    down = SparseConv3d(64, 128, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=True,
                        indice_key="spconv_down2")
    assert down.weight.shape == (128, 3, 1, 1, 64) and down.bias.shape == (128,)
    inv = SparseInverseConv3d(64, 32, 3, "spconv3")
    assert inv.indice_key == "spconv3" and inv.bias is None
    SparseConv3d(2, 2, 3, dilation=1)
    with pytest.raises(NotImplementedError):
        SparseConv3d(2, 2, 3, dilation=2)
    with pytest.raises(NotImplementedError):
        SparseMaxPool3d(2, dilation=(1, 2, 1))
    with pytest.raises(ValueError):
        SubMConv3d(2, 2, 3, stride=2)
    with pytest.raises(ValueError):
        SubMConv3d(2, 2, (3, 3))
    assert SparseMaxPool3d(2).stride == (2, 2, 2)
    assert "indice_key='subm1'" in repr(conv)


def test_subm_rulebook_shared_by_indice_key(sp):
    x = sp.random_sparse((5, 6, 7), 1, 0.3, 4, seed=2)
    net = SparseSequential(SubMConv3d(4, 8, 3, indice_key="a"), nn.ReLU(),
                           SubMConv3d(8, 8, 3, indice_key="a"))
    out = net(x)
    entry = out.indice_dict["a"]
    assert entry.indices is x.indices
    calls = []
    original = net[2]._rulebook

    def spy(t):
        rb = original(t)
        calls.append(rb)
        return rb

    net[2]._rulebook = spy
    net(x)
    assert calls and calls[0] is x.indice_dict["a"].rulebook
    with pytest.raises(ValueError, match="kernel"):
        SubMConv3d(4, 8, 5, indice_key="a")(x)
    other = sp.random_sparse((5, 6, 7), 1, 0.2, 4, seed=3)
    other.indice_dict = x.indice_dict
    with pytest.raises(ValueError, match="other sites"):
        SubMConv3d(4, 8, 3, indice_key="a")(other)


def test_inverse_conv_errors(sp):
    x = sp.random_sparse((6, 6, 6), 1, 0.3, 2, seed=4)
    with pytest.raises(ValueError, match="needs the SparseConv3d"):
        SparseInverseConv3d(2, 2, 3, indice_key="nope")(x)
    y = SparseConv3d(2, 3, 3, 2, 1, indice_key="d")(x)
    with pytest.raises(ValueError, match="kernel"):
        SparseInverseConv3d(3, 2, 2, indice_key="d")(y)
    with pytest.raises(ValueError, match="not the output sites"):
        SparseInverseConv3d(2, 2, 3, indice_key="d")(x)
    with pytest.raises(ValueError, match="belongs to"):
        SubMConv3d(3, 3, 3, indice_key="d")(y)
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(5, 3, 3)(x)
    with pytest.raises(TypeError):
        SubMConv3d(2, 3, 3)(x.features)


def test_sequential_passes_features_to_dense_modules(sp):
    x = sp.random_sparse((5, 6, 7), 2, 0.3, 4, torch.float32, seed=5)
    torch.manual_seed(0)
    net = SparseSequential(OrderedDict([
        ("conv", SubMConv3d(4, 8, 3, indice_key="s")),
        ("bn", nn.BatchNorm1d(8, eps=1e-3, momentum=0.01)),
        ("relu", nn.ReLU()),
    ]))
    out = net(x)
    manual = torch.relu(net.bn(net.conv(x).features))
    torch.testing.assert_close(out.features, manual)
    assert list(net.state_dict()) == ["conv.weight", "bn.weight", "bn.bias", "bn.running_mean",
                                      "bn.running_var", "bn.num_batches_tracked"]
    positional = SparseSequential(SubMConv3d(4, 8, 3), nn.ReLU())
    assert list(positional.state_dict()) == ["0.weight"]
    assert positional[1].__class__ is nn.ReLU and len(positional) == 2


def test_empty_tensor(sp):
    x = SparseTensor(torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 4, dtype=torch.int32),
                     (4, 4, 4), 1)
    net = SparseSequential(SubMConv3d(3, 4, 3, indice_key="s"), nn.BatchNorm1d(4),
                           SparseConv3d(4, 5, 3, 2, 1, indice_key="d"),
                           SparseInverseConv3d(5, 2, 3, indice_key="d"))
    out = net(x)
    assert out.features.shape == (0, 2)
    out.features.sum().backward()
    assert x.features.grad.shape == (0, 3)
    assert SparseMaxPool3d(2)(x).features.shape == (0, 3)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_features(sp, dtype):
    x32 = sp.random_sparse((6, 6, 6), 1, 0.3, 8, torch.float32, seed=6)
    torch.manual_seed(1)
    net32 = SparseSequential(SubMConv3d(8, 8, 3, bias=True, indice_key="s"),
                             SparseConv3d(8, 8, 3, 2, 1, indice_key="d"),
                             SparseInverseConv3d(8, 4, 3, indice_key="d"))
    net = SparseSequential(SubMConv3d(8, 8, 3, bias=True, indice_key="s"),
                           SparseConv3d(8, 8, 3, 2, 1, indice_key="d"),
                           SparseInverseConv3d(8, 4, 3, indice_key="d"))
    net.load_state_dict(net32.state_dict())
    net = net.to(dtype)
    xh = x32.replace_feature(x32.features.to(dtype).requires_grad_(True))
    out = net(xh)
    assert out.features.dtype == dtype
    ref = net32(x32.replace_feature(xh.features.detach().float()))
    torch.testing.assert_close(out.features.float(), ref.features, rtol=3e-2, atol=3e-2)
    out.features.float().sum().backward()
    assert xh.features.grad.dtype == dtype and net[0].weight.grad.dtype == dtype
    assert torch.isfinite(net[0].weight.grad.float()).all()


def test_rulebook_padding_invariants(sp):
    x = sp.random_sparse((8, 8, 8), 2, 0.3, 1, seed=8)
    rb = subm_rulebook(x, (3, 3, 3))
    n = x.indices.shape[0]
    assert rb.identity_offset == 13 and rb.num_in == rb.num_out == n
    assert rb.chunk <= MAX_CHUNK and rb.num_pairs % rb.chunk == 0
    assert rb.chunk_offsets.numel() == rb.num_pairs // rb.chunk
    assert rb.in_rows.dtype == torch.int32 and rb.pad.shape == rb.in_rows.shape
    real = ~rb.pad
    assert bool((rb.in_rows[rb.pad] == 0).all()) and bool((rb.out_rows[rb.pad] == 0).all())
    # symmetric: the reversed pair set equals the pair set (offset k <-> 26 - k)
    offs = rb.chunk_offsets.repeat_interleave(rb.chunk)[real]
    ins, outs = rb.in_rows[real].long(), rb.out_rows[real].long()
    pairs = torch.stack([ins, outs, offs], 1)
    mirrored = torch.stack([outs, ins, 26 - offs], 1)

    def canon(t):
        key = (t[:, 0] * n + t[:, 1]) * 27 + t[:, 2]
        return key.sort().values

    assert torch.equal(canon(pairs), canon(mirrored))
    # every pair is a true neighbour at its offset
    c = x.indices.long()
    d = c[pairs[:, 0]] - c[pairs[:, 1]]
    k = pairs[:, 2]
    expect = torch.stack([torch.zeros_like(k), k // 9 - 1, (k // 3) % 3 - 1, k % 3 - 1], 1)
    assert torch.equal(d, expect)


def test_convolutions_under_autocast_compute_as_without(sp):
    """Autocast (CPU bf16, as ``train.cpu_bf16``; CUDA fp16 under ``train.amp`` alike) must
    not reach the engine's GEMMs: float32 features give the float32 result, with gradients."""
    x = sp.random_sparse((6, 6, 6), 1, 0.3, 8, torch.float32, seed=7)
    torch.manual_seed(2)
    net = SparseSequential(SubMConv3d(8, 8, 3, bias=True, indice_key="s"),
                           SparseConv3d(8, 8, 3, 2, 1, indice_key="d"),
                           SparseMaxPool3d(1),
                           SparseInverseConv3d(8, 4, 3, indice_key="d"))
    results = []
    for autocast in (False, True):
        xf = x.replace_feature(x.features.clone().requires_grad_(True))
        net.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = net(xf)
        assert out.features.dtype == torch.float32
        out.features.sum().backward()
        results.append((out.features.detach(), xf.features.grad, net[0].weight.grad.clone()))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b)
