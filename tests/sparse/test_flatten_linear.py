"""SparseFlattenLinear against its definition: ``nn.Linear`` on ``x.dense()`` flattened."""

from __future__ import annotations

import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from parta2.sparse import (
    SparseFlattenLinear,
    SparseTensor,
    sparse_flatten_linear,
    weight_from_dense,
    weight_to_dense,
)


def random_sparse(shape, batch, occupancy, channels, dtype=torch.float64, seed=0) -> SparseTensor:
    """Random unique sites (at least one), shuffled, with N(0, 1) features."""
    g = torch.Generator().manual_seed(seed)
    cells = shape[0] * shape[1] * shape[2]
    flat = torch.randperm(batch * cells, generator=g)[:max(1, round(occupancy * batch * cells))]
    b, rem = flat // cells, flat % cells
    idx = torch.stack([b, rem // (shape[1] * shape[2]), rem // shape[2] % shape[1], rem % shape[2]], 1)
    feats = torch.randn(len(flat), channels, generator=g, dtype=torch.float64).to(dtype)
    return SparseTensor(feats, idx.int(), shape, batch)


def _reference(x: SparseTensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The oracle: the dense volume (B, C, D, H, W) flattened, times the nn.Linear weight."""
    flat = x.dense().reshape(x.batch_size, -1)
    return nn.functional.linear(flat, weight_to_dense(weight), bias)


def _case(shape, batch, occ, channels, out, seed, dtype=torch.float64):
    x = random_sparse(shape, batch, occ, channels, dtype, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    cells = shape[0] * shape[1] * shape[2]
    w = torch.randn(cells, channels, out, generator=g, dtype=torch.float64).to(dtype)
    b = torch.randn(out, generator=g, dtype=torch.float64).to(dtype)
    return x, w, b


def _grads(fn, x, w, b, seed=3):
    feats = x.features.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)
    b = b.clone().requires_grad_(True)
    y = fn(x.replace_feature(feats), w, b)
    r = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed), dtype=y.dtype)
    (y * r).sum().backward()
    return y.detach(), feats.grad, w.grad, b.grad


@settings(max_examples=25, deadline=None)
@given(d=st.integers(1, 4), h=st.integers(1, 4), w=st.integers(1, 4), batch=st.integers(1, 5),
       occ=st.floats(0.05, 1.0), channels=st.integers(1, 6), out=st.integers(1, 5),
       seed=st.integers(0, 10_000))
def test_sites_equal_the_dense_linear_with_gradients(d, h, w, batch, occ, channels, out, seed):
    x, wt, b = _case((d, h, w), batch, occ, channels, out, seed)
    want = _grads(_reference, x, wt, b)
    for sites in (True, False):
        got = _grads(lambda x, w, b, sites=sites: sparse_flatten_linear(x, w, b, sites=sites), x, wt, b)
        for g, e in zip(got, want):
            torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)


def test_gradcheck():
    x, w, b = _case((2, 3, 2), 3, 0.4, 3, 2, seed=7)
    feats = x.features.clone().requires_grad_(True)
    w.requires_grad_(True)
    b.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda f, w, b: sparse_flatten_linear(x.replace_feature(f), w, b, sites=True), (feats, w, b))


def test_no_site_gives_the_bias_and_zero_weight_gradient():
    x = SparseTensor(torch.zeros(0, 4, dtype=torch.float64, requires_grad=True),
                     torch.zeros(0, 4, dtype=torch.int32), (2, 2, 2), 3)
    w = torch.randn(8, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(5, dtype=torch.float64, requires_grad=True)
    y = sparse_flatten_linear(x, w, b, sites=True)
    assert torch.equal(y, b.detach().expand(3, 5))
    y.sum().backward()
    assert torch.equal(w.grad, torch.zeros_like(w))
    assert torch.equal(b.grad, torch.full((5,), 3.0, dtype=torch.float64))
    assert x.features.grad.shape == (0, 4)


def test_wide_reductions_split_in_order():
    """C > 256 (forward / input gradient) and > 256 sites in one cell (weight gradient)."""
    x, w, b = _case((1, 1, 2), 300, 1.0, 300, 3, seed=11)
    want = _grads(_reference, x, w, b)
    got = _grads(lambda x, w, b: sparse_flatten_linear(x, w, b, sites=True), x, w, b)
    for g, e in zip(got, want):
        torch.testing.assert_close(g, e, rtol=1e-11, atol=1e-11)


def test_bitwise_the_same_on_1_and_2_threads():
    """The site path runs on SITE_THREADS (1) threads whatever torch's count."""
    x, w, b = _case((7, 7, 7), 64, 0.14, 64, 32, seed=2, dtype=torch.float32)
    runs = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        runs.append(_grads(lambda x, w, b: sparse_flatten_linear(x, w, b, sites=True), x, w, b))
    for a, c in zip(*runs):
        assert torch.equal(a, c)


def test_module_loads_an_nn_linear_weight():
    """Checkpoints of a plain ``nn.Linear`` after ``dense()`` load into the layer unchanged in
    function."""
    shape, c, f = (2, 3, 4), 5, 6
    linear = nn.Linear(c * 24, f).double()
    layer = SparseFlattenLinear(c, shape, f).double()
    layer.load_state_dict(linear.state_dict())
    x = random_sparse(shape, 4, 0.3, c, seed=1)
    torch.testing.assert_close(layer(x), linear(x.dense().reshape(4, -1)), rtol=1e-12, atol=1e-12)
    assert torch.equal(weight_to_dense(layer.weight.detach()), linear.weight.detach())
    assert torch.equal(weight_from_dense(linear.weight.detach(), 24), layer.weight.detach())


def test_a_weight_of_another_grid_is_refused():
    x = random_sparse((2, 2, 2), 1, 0.5, 3, seed=0)
    with pytest.raises(ValueError, match=r"does not fit a \(2, 2, 2\) grid of 3 channels"):
        sparse_flatten_linear(x, torch.zeros(9, 3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="not a multiple of 7 cells"):
        weight_from_dense(torch.zeros(2, 15), 7)


class _Head(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc = SparseFlattenLinear(3, (2, 2, 3), 4, bias=False)
        self.out = nn.Linear(4, 1)

    def forward(self, x):
        return self.out(torch.relu(self.fc(x))).sum()


def _adamw_step(model, opt, x):
    opt.zero_grad()
    model(x).backward()
    opt.step()


def test_a_checkpoint_of_the_dense_layout_loads_and_resumes_exactly():
    """A model and AdamW state saved while the layer was an ``nn.Linear`` (F, C·K): the weight
    through ``load_model_state`` and the moments through ``upgrade_optimizer_state`` continue
    bitwise as the run that never changed layout."""
    from parta2.engine.checkpoint import load_model_state
    from parta2.sparse import upgrade_optimizer_state

    xs = [random_sparse((2, 2, 3), 2, 0.5, 3, torch.float32, seed=s) for s in range(3)]
    torch.manual_seed(0)
    model = _Head()
    opt = torch.optim.AdamW(model.parameters(), lr=0.01)
    for x in xs[:2]:
        _adamw_step(model, opt, x)
    saved_model, saved_opt = copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict())
    legacy_model = {**saved_model, "fc.weight": weight_to_dense(saved_model["fc.weight"])}
    legacy_opt = {**saved_opt, "state": {i: {k: weight_to_dense(v) if v.dim() == 3 else v
                                             for k, v in st.items()}
                                         for i, st in saved_opt["state"].items()}}
    assert legacy_model["fc.weight"].shape == (4, 36)
    assert any(v.shape == (4, 36) for st in legacy_opt["state"].values() for v in st.values())

    resumed = _Head()
    load_model_state(resumed, {"model": legacy_model})
    opt2 = torch.optim.AdamW(resumed.parameters(), lr=0.01)
    opt2.load_state_dict(upgrade_optimizer_state(resumed, opt2, legacy_opt))
    _adamw_step(model, opt, xs[2])
    _adamw_step(resumed, opt2, xs[2])
    for (name, a), b in zip(model.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
