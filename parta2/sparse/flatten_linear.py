"""A linear layer on the flattened dense volume of a :class:`SparseTensor`, computed on its sites.

Stage II of Part-A² flattens every RoI's (C, 7, 7, 7) volume and feeds it to a fully
connected layer (paper §3.4): a (R, C·343) @ (C·343, F) GEMM whose input is mostly zeros
(about 14 % of the cells are occupied on a trained demo model), and whose weight gradient
writes the whole C·343 × F matrix from that mostly-zero input. Summed over the occupied
sites instead, the same layer is one small GEMM per occupied cell::

    y[b] = bias + sum over sites i of frame b:  features[i] @ weight[cell(i)]

with ``weight`` stored cell-major, (K, C, F), K = D·H·W, so that ``weight[k]`` is one
contiguous (C, F) matrix for the forward, the input gradient and the weight gradient alike.
``weight[k, c]`` is the row of input ``(c, cell k)``; the channel-major flattening of
``x.dense()`` (``(B, C, D, H, W).reshape(B, -1)``, column ``c·K + k``, what a plain
``nn.Linear`` after ``dense()`` sees) is converted by :func:`weight_from_dense` /
:func:`weight_to_dense`, and old checkpoints that stored such an ``nn.Linear`` load as they
are (:meth:`SparseFlattenLinear._load_from_state_dict`).

The site path runs on CPU tensors (one GEMM per occupied cell is cheaper than the dense
GEMM there: benchmarks/RESULTS.md); on other devices and under graph capture the layer is
the dense GEMM of the same weight, ``x.dense(channels_first=False).reshape(B, K·C) @
weight.reshape(K·C, F)`` (no copy of the weight). Both give the same result up to float
rounding. The site path runs on ``SITE_THREADS`` (1) threads, so it gives the same bits
whatever torch's thread count; on more, it would not: its GEMMs have as many rows as a cell
has sites, and MKL rounds GEMMs of 5-11 rows differently on 1 and 2 threads (measured on AMD
Zen 5), as it does the 87 808-long reductions of the dense GEMM, which it splits. With 2
or more threads the cells go in two halves side by side (:func:`parta2.intra_op.side_by_side`),
each half's GEMMs on one thread: the same GEMMs, so the same bits.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from parta2.capture import capturing
from parta2.intra_op import at_most, side_by_side

from .functional import _mm  # out = a @ b, reductions split at MAX_REDUCTION, in order
from .tensor import SparseTensor

__all__ = ["SparseFlattenLinear", "sparse_flatten_linear", "weight_from_dense", "weight_to_dense",
           "upgrade_model_state", "upgrade_optimizer_state"]


def weight_from_dense(dense: Tensor, cells: int) -> Tensor:
    """An ``nn.Linear`` weight (F, C·K) on the channel-major flattening -> (K, C, F) contiguous."""
    f, ck = dense.shape
    if ck % cells:
        raise ValueError(f"weight_from_dense: {ck} input columns are not a multiple of {cells} cells")
    return dense.reshape(f, ck // cells, cells).permute(2, 1, 0).contiguous()


def weight_to_dense(weight: Tensor) -> Tensor:
    """(K, C, F) -> the ``nn.Linear`` weight (F, C·K) on the channel-major flattening."""
    k, c, f = weight.shape
    return weight.permute(2, 1, 0).reshape(f, c * k).contiguous()


#: Intra-op threads of the site path on the CPU (``None``: torch's setting). Its GEMMs have
#: about ten rows: waking a second (passively waiting) thread for each cost more than it
#: saved -- the demo layer's forward took 64 ms on 2 threads and 18 on 1 (AMD Zen 5,
#: benchmarks/bench_flatten_linear.py). Its two halves of the cells side by side took 14-17 ms
#: on 2 threads against 23-27 ms on 1.
SITE_THREADS: int | None = 1


def _halves(counts: list[int]) -> tuple[int, int]:
    """``(cut, sites)``: cells ``[0, cut)`` hold ``sites`` sites, about half of them. Each
    cell's GEMMs write rows and a weight slice of their own, so the halves can run side by
    side (:func:`parta2.intra_op.side_by_side`) with the same bits as one after the other."""
    half, acc = sum(counts) / 2, 0
    for k, n in enumerate(counts):
        if acc + n / 2 > half:
            return k, acc
        acc += n
    return len(counts), acc


class _SiteLinearFunction(torch.autograd.Function):
    """Sites sorted by cell; ``counts[k]`` sites in cell k (a Python list)."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, bias: Tensor | None, frame: Tensor,
                counts: list[int], batch_size: int):
        threads = torch.get_num_threads()  # shared by the two halves of the cells
        with torch.autocast(features.device.type, enabled=False), at_most(SITE_THREADS, features.device):
            x = features.to(weight.dtype).contiguous()
            per_site = x.new_empty(x.shape[0], weight.shape[2])

            def cells(lo: int, hi: int, start: int) -> None:
                for k in range(lo, hi):
                    n = counts[k]
                    if n:
                        _mm(x[start:start + n], weight[k], per_site[start:start + n])
                        start += n

            cut, at = ctx.halves = _halves(counts)
            side_by_side(lambda: cells(0, cut, 0), lambda: cells(cut, len(counts), at),
                         features.device, threads)
            out = x.new_zeros(batch_size, weight.shape[2])
            if bias is not None:
                out += bias
            out.index_add_(0, frame, per_site)
        ctx.counts = counts
        ctx.has_bias = bias is not None
        ctx.save_for_backward(x, weight, frame)
        return out.to(features.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        x, weight, frame = ctx.saved_tensors
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        counts = ctx.counts
        threads = torch.get_num_threads()
        with torch.autocast(grad_out.device.type, enabled=False), at_most(SITE_THREADS, grad_out.device):
            g = grad_out.to(weight.dtype).contiguous().index_select(0, frame)  # (N, F) per site
            dx = x.new_empty(x.shape) if need_x else None
            dw = torch.empty_like(weight) if need_w else None

            def cells(lo: int, hi: int, start: int) -> None:
                for k in range(lo, hi):
                    n = counts[k]
                    if not n:
                        if need_w:
                            dw[k].zero_()
                        continue
                    gk = g[start:start + n]
                    if need_x:
                        _mm(gk, weight[k].t(), dx[start:start + n])
                    if need_w:
                        _mm(x[start:start + n].t(), gk, dw[k])
                    start += n

            cut, at = ctx.halves
            side_by_side(lambda: cells(0, cut, 0), lambda: cells(cut, len(counts), at),
                         grad_out.device, threads)
            db = None
            if need_b and ctx.has_bias:
                db = grad_out.to(weight.dtype).sum(0)
        return dx, dw, db, None, None, None


def sparse_flatten_linear(x: SparseTensor, weight: Tensor, bias: Tensor | None = None,
                          sites: bool | None = None) -> Tensor:
    """``bias + weight · flatten(x.dense()[b])`` for every frame b: (B, F).

    Args:
        x: features (N, C) on unique sites (N, 4) ``[b, z, y, x]`` of a (D, H, W) grid.
        weight: (K, C, F) cell-major, K = D·H·W (module docstring).
        bias: (F,) or None.
        sites: the site path (True) or the dense GEMM (False); None: the site path for CPU
            tensors outside graph capture.
    """
    k, c, f = weight.shape
    cells = math.prod(x.spatial_shape)
    if k != cells or x.features.shape[1] != c:
        raise ValueError(f"sparse_flatten_linear: weight {tuple(weight.shape)} does not fit a "
                         f"{tuple(x.spatial_shape)} grid of {x.features.shape[1]} channels")
    if sites is None:
        sites = x.features.device.type == "cpu" and not capturing()
    if not sites:
        dense = x.dense(channels_first=False).reshape(x.batch_size, k * c)
        y = dense.to(weight.dtype) @ weight.reshape(k * c, f)
        return (y if bias is None else y + bias).to(x.features.dtype)
    idx = x.indices.long()
    d, h, w = x.spatial_shape
    cell = (idx[:, 1] * h + idx[:, 2]) * w + idx[:, 3]
    order = torch.argsort(cell, stable=True)
    counts = torch.bincount(cell, minlength=k).tolist()
    return _SiteLinearFunction.apply(x.features[order], weight, bias, idx[order, 0], counts,
                                     x.batch_size)


class SparseFlattenLinear(nn.Module):
    """``nn.Linear(C·D·H·W, F)`` after ``x.dense()``, computed on the sites (module docstring).

    Args:
        channels: C, the input's feature channels.
        spatial_shape: (D, H, W) of the input grid.
        out_features: F.
        bias: learn an additive bias (as ``nn.Linear``).

    ``weight`` is (K, C, F), K = D·H·W. :meth:`reset_parameters` draws ``nn.Linear``'s
    default init for C·K inputs. ``nn.init``'s fan-based inits would read the wrong fans
    from the 3-D shape: use :attr:`in_features` (C·K) and :attr:`out_features` (F).
    """

    def __init__(self, channels: int, spatial_shape: tuple[int, int, int], out_features: int,
                 bias: bool = True):
        super().__init__()
        self.channels = int(channels)
        self.spatial_shape = tuple(int(n) for n in spatial_shape)
        self.cells = math.prod(self.spatial_shape)
        self.in_features = self.channels * self.cells
        self.out_features = int(out_features)
        self.weight = nn.Parameter(torch.empty(self.cells, self.channels, self.out_features))
        self.bias = nn.Parameter(torch.empty(self.out_features)) if bias else None
        #: the site path (True), the dense GEMM (False), or by device (None: sites on CPU).
        self.sites: bool | None = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight, -bound, bound)  # nn.Linear's bounds for the same fan-in
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: SparseTensor) -> Tensor:
        """(B, F) for the B frames of ``x``."""
        return sparse_flatten_linear(x, self.weight, self.bias, self.sites)

    def upgrade_weight(self, tensor):
        """A tensor shaped like the equivalent ``nn.Linear`` weight (F, C·K) -- a checkpoint
        written before this layer, or its optimiser moments -- in this layer's (K, C, F)
        layout; anything else unchanged."""
        if isinstance(tensor, Tensor) and tuple(tensor.shape) == (self.out_features, self.in_features):
            return weight_from_dense(tensor, self.cells)
        return tensor

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        key = prefix + "weight"
        if key in state_dict:
            state_dict[key] = self.upgrade_weight(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def extra_repr(self) -> str:
        return (f"channels={self.channels}, spatial_shape={self.spatial_shape}, "
                f"out_features={self.out_features}, bias={self.bias is not None}")


def upgrade_model_state(model: nn.Module, state: dict) -> dict:
    """``state`` (a ``model.state_dict()`` as saved) with the weight of every
    :class:`SparseFlattenLinear` of ``model`` that was saved as an ``nn.Linear`` weight turned
    into the layer's cell-major layout (a new dict; the tensors of other keys are shared)."""
    out = dict(state)
    for name, m in model.named_modules():
        key = f"{name}.weight" if name else "weight"
        if isinstance(m, SparseFlattenLinear) and key in out:
            out[key] = m.upgrade_weight(out[key])
    return out


def upgrade_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer, state: dict) -> dict:
    """An ``optimizer.state_dict()`` saved before ``model``'s :class:`SparseFlattenLinear`
    layers took their cell-major weight: the per-weight tensors (Adam's moments, momentum)
    of those weights in the new layout, so that training resumes exactly (a permutation).
    ``optimizer`` is the live one, whose parameter order numbers the saved state."""
    layers = {id(m.weight): m for m in model.modules() if isinstance(m, SparseFlattenLinear)}
    params = [p for group in optimizer.param_groups for p in group["params"]]
    per_param = dict(state.get("state", {}))
    for i, p in enumerate(params):
        layer = layers.get(id(p))
        if layer is not None and i in per_param:
            per_param[i] = {k: layer.upgrade_weight(v) for k, v in per_param[i].items()}
    return {**state, "state": per_param}
