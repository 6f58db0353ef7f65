"""update_bn_stats: running statistics = the plain average of the per-batch statistics."""

from __future__ import annotations

import torch
from torch import nn

from parta2.engine.precise_bn import bn_layers, update_bn_stats


class TwoBranch(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 4)
        self.bn = nn.BatchNorm1d(4, momentum=0.1)
        self.skipped = nn.BatchNorm1d(4)  # never called: must keep its statistics
        self.drop = nn.Dropout(0.0)

    def forward(self, x):
        return self.drop(self.bn(self.lin(x)))


def test_statistics_are_the_average_of_the_batch_statistics():
    torch.manual_seed(0)
    model = TwoBranch().eval()
    batches = [torch.randn(5 + k, 3) * (k + 1) + k for k in range(4)]
    before_skipped = model.skipped.running_mean.clone(), model.skipped.running_var.clone()
    n = update_bn_stats(model, batches)
    assert n == 4
    with torch.no_grad():
        feats = [model.lin(b) for b in batches]
    want_mean = torch.stack([f.mean(0) for f in feats]).mean(0)
    want_var = torch.stack([f.var(0, unbiased=True) for f in feats]).mean(0)
    torch.testing.assert_close(model.bn.running_mean, want_mean)
    torch.testing.assert_close(model.bn.running_var, want_var)
    assert torch.equal(model.skipped.running_mean, before_skipped[0])
    assert torch.equal(model.skipped.running_var, before_skipped[1])
    assert not model.training and model.bn.momentum == 0.1  # mode and momentum restored
    assert bn_layers(model) == [model.bn, model.skipped]


def test_no_batches_change_nothing_and_reduce_is_applied():
    model = TwoBranch()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    assert update_bn_stats(model, []) == 0
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k
    assert model.training
    seen = []

    def reduce(t):  # a stand-in all-reduce: records what every layer contributes
        seen.append(t.clone())
        return t

    torch.manual_seed(1)
    batches = [torch.randn(6, 3) for _ in range(3)]
    update_bn_stats(model, batches, reduce=reduce)
    with torch.no_grad():
        want = torch.stack([model.lin(b).mean(0) for b in batches]).mean(0)
    torch.testing.assert_close(model.bn.running_mean, want)
    assert len(seen) == 2 * 3  # mean, var and count for each of the two layers


def test_gradients_and_parameters_untouched():
    torch.manual_seed(2)
    model = TwoBranch()
    params = [p.clone() for p in model.parameters()]
    update_bn_stats(model, [torch.randn(4, 3) for _ in range(2)])
    assert all(torch.equal(a, b) for a, b in zip(params, model.parameters()))
    assert all(p.grad is None for p in model.parameters())


def test_calibrate_in_eval_normalises_each_layer_on_its_own_input():
    from parta2.engine.precise_bn import calibrate_bn_in_eval

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(8, 16), nn.BatchNorm1d(16), nn.ReLU(),
                        nn.Linear(16, 4), nn.BatchNorm1d(4)).eval()
    x = 3.0 + 5.0 * torch.randn(64, 8)
    with torch.no_grad():  # the initial statistics do not normalise
        assert float((net(x).var(0, unbiased=False) - 1).abs().max()) > 0.2
    assert calibrate_bn_in_eval(net, lambda: net(x)) == 2
    assert not net.training
    with torch.no_grad():
        y, z = net(x), net[:2](x)
    torch.testing.assert_close(y.mean(0), torch.zeros(4), atol=1e-4, rtol=0)
    torch.testing.assert_close(y.var(0, unbiased=False), torch.ones(4), atol=1e-3, rtol=0)
    # the first layer was set from its own input, before the second ran
    torch.testing.assert_close(z.var(0, unbiased=False), torch.ones(16), atol=1e-3, rtol=0)
    before = net[1].running_mean.clone()
    assert calibrate_bn_in_eval(net, lambda: net(x[:1])) == 0  # one row: statistics kept
    assert torch.equal(net[1].running_mean, before)
    assert not net[1]._forward_pre_hooks  # hooks removed
