"""Precise BatchNorm statistics: re-estimate every BN layer's running mean and variance.

During training a BatchNorm layer keeps an exponential moving average of its batch
statistics (``momentum`` 0.1: about the last ten batches). With small batches (one or two
LiDAR frames, each a different scene) and weights that still move, that estimate is noisy
and stale, and evaluation runs the network with it. Measured on a 512-step run of the
small synthetic config (batch 1, cosine schedule), Car AP R40 moderate on val, moving
averages -> re-estimated over 48 training frames with the final weights: 2D 24.7 -> 36.2,
BEV 10.2 -> 12.4, 3D 2.1 -> 2.6; mid-run (step 384, lr still high) the moving averages made
the evaluation meaningless (2D AP 0.5).

:func:`update_bn_stats` runs the model in training mode, without gradients, over a fixed
set of training batches and sets each layer's running mean / variance to the plain average
of the per-batch statistics (what "precise BN" of Wu & Johnson, "Rethinking Batch in
BatchNorm", 2021, recommends, and detectron2's ``PreciseBN`` hook does). Training is not
changed by it: in training mode BatchNorm normalises with the batch's own statistics and
never reads the running ones.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import nn

__all__ = ["bn_layers", "calibrate_bn_in_eval", "update_bn_stats"]


def bn_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The BatchNorm layers of ``model`` that track running statistics, in module order."""
    return [m for m in model.modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


@torch.no_grad()
def update_bn_stats(model: nn.Module, batches: Iterable, forward: Callable | None = None,
                    reduce: Callable[[torch.Tensor], torch.Tensor] | None = None) -> int:
    """Replace the running statistics of every BN layer by their average over ``batches``.

    Args:
        model: the model; left in the mode it came in.
        batches: the inputs, each passed to ``forward`` (default ``model(batch)``) in
            training mode. Use training data with its augmentation, the distribution the
            layers normalise in training.
        reduce: optional element-wise mean over processes; with it each layer's statistics
            are averaged over the batches of every process (weighted by how many batches
            each process ran it on). Every process must call this with the same model.

    Returns:
        The number of batches used. A layer that ran in none of them keeps its statistics.
    """
    layers = bn_layers(model)
    if not layers:
        return 0
    forward = forward or model
    was_training = model.training
    saved = [(bn.momentum, bn.running_mean.clone(), bn.running_var.clone()) for bn in layers]
    mean = [torch.zeros_like(bn.running_mean) for bn in layers]
    var = [torch.zeros_like(bn.running_var) for bn in layers]
    calls = [0] * len(layers)  # batches in which each layer ran (heads may skip a batch)
    ran = [False] * len(layers)

    def hook(k):
        def mark(_module, _inputs, _output):
            ran[k] = True
        return mark

    handles = [bn.register_forward_hook(hook(k)) for k, bn in enumerate(layers)]
    for bn in layers:
        bn.momentum = 1.0  # running stats := this batch's statistics
    model.train()
    n = 0
    try:
        for batch in batches:
            ran[:] = [False] * len(layers)
            forward(batch)
            n += 1
            for k, bn in enumerate(layers):
                if ran[k]:
                    calls[k] += 1
                    mean[k] += (bn.running_mean - mean[k]) / calls[k]  # average over batches
                    var[k] += (bn.running_var - var[k]) / calls[k]
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
        for bn, (momentum, old_mean, old_var) in zip(layers, saved):
            bn.momentum = momentum
            bn.running_mean.copy_(old_mean)
            bn.running_var.copy_(old_var)
    if n == 0:
        return 0
    for k, bn in enumerate(layers):
        if reduce is not None:  # every process takes part, whatever its own counts
            m = reduce(mean[k] * calls[k])
            v = reduce(var[k] * calls[k])
            c = float(reduce(torch.tensor([float(calls[k])], device=m.device))[0])
            if c > 0:
                bn.running_mean.copy_(m / c)
                bn.running_var.copy_(v / c)
        elif calls[k]:
            bn.running_mean.copy_(mean[k])
            bn.running_var.copy_(var[k])
    return n


@torch.no_grad()
def calibrate_bn_in_eval(model: nn.Module, forward: Callable[[], object]) -> int:
    """Set every BN layer's running statistics to those of its own input in one eval-mode
    call of ``forward()`` (no targets needed), so that each layer normalises what reaches it.

    For untrained models in tests and benchmarks: with random weights and the initial
    statistics (mean 0, variance 1) activations shrink layer by layer — to ~1e-7 at the
    RoI head of the demo architecture — and every score ends up tied at 0.5, where float
    rounding, not the model, decides the order. Statistics come from one call (a layer's
    channels over all rows, or all pixels); a layer whose input has fewer than 2 rows keeps
    its own. Returns the number of layers set.
    """
    done = []

    def set_stats(bn, args):
        x = args[0]
        if x.shape[0] < 2 or bn in done:
            return
        dims = [0, *range(2, x.dim())]
        bn.running_mean.copy_(x.mean(dims))
        bn.running_var.copy_(x.var(dims, unbiased=False))
        done.append(bn)

    handles = [bn.register_forward_pre_hook(set_stats) for bn in bn_layers(model)]
    try:
        forward()
    finally:
        for h in handles:
            h.remove()
    return len(done)
