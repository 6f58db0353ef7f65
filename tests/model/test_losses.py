"""Loss helpers against their formulas."""

from __future__ import annotations

import math

import torch

from parta2.model.losses import sigmoid_focal_loss, smooth_l1, weighted_sum


def test_focal_loss_formula():
    logits = torch.tensor([[2.0, -1.0], [0.0, 3.0]], dtype=torch.float64)
    target = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    got = sigmoid_focal_loss(logits, target, 0.25, 2.0)
    want = torch.empty_like(got)
    for i in range(2):
        for j in range(2):
            p = 1 / (1 + math.exp(-float(logits[i, j])))
            pt, at = (p, 0.25) if target[i, j] == 1 else (1 - p, 0.75)
            want[i, j] = -at * (1 - pt) ** 2 * math.log(pt)
    assert torch.allclose(got, want, atol=1e-12)


def test_smooth_l1_and_nan_targets():
    pred = torch.tensor([0.0, 0.05, 1.0, 2.0])
    tgt = torch.tensor([0.0, 0.0, 0.0, float("nan")])
    beta = 0.1
    got = smooth_l1(pred, tgt, beta)
    assert torch.allclose(got, torch.tensor([0.0, 0.5 * 0.05**2 / beta, 1.0 - 0.05, 0.0]))
    assert torch.equal(smooth_l1(pred[:3], tgt[:3], 0.0), pred[:3].abs())


def test_weighted_sum_normalises_and_keeps_graph():
    x = torch.ones(4, 3, requires_grad=True)
    out = weighted_sum(x, torch.tensor([1.0, 0.0, 1.0, 0.0]), torch.tensor(2))
    assert float(out.detach()) == 3.0
    zero = weighted_sum(x, torch.zeros(4), 0)
    zero.backward()
    assert float(zero.detach()) == 0.0 and x.grad is not None
