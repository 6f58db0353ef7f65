"""Gather -> GEMM -> scatter kernels of the torch backend, with hand-written backward.

Shapes: N input rows, M output rows, Cin / Cout channels, K kernel offsets,
P rulebook pairs (see :mod:`parta2.sparse.rulebook`).

Forward, per offset group of the rulebook: gather the input rows of its pairs
(``index_select``), one ``mm`` per offset with ``W[k]`` (Cin, Cout), then one
``index_add_`` into the output rows; the submanifold centre offset is a single
dense ``x @ W[centre]``. Backward runs the same pairs the other way for the input
gradient, and reduces the weight gradient over fixed ``chunk``-row blocks with
one ``bmm`` per group followed by an in-order ``index_add_``.

Determinism (CPU): every GEMM reduces over at most ``MAX_REDUCTION`` (<= 256)
elements, which MKL never splits across threads, and every accumulation across
pairs is an ``index_add_`` whose per-row order is fixed, so outputs and
gradients are bitwise identical for any ``torch.set_num_threads`` (tested for 1
vs 2 threads). On CUDA ``index_add_`` uses atomics and is not deterministic.

float16/bfloat16 features are computed in float32 and rounded once at the end.
"""

from __future__ import annotations

import torch

from .rulebook import Rulebook

__all__ = ["sparse_conv", "sparse_max_pool"]

# Largest GEMM reduction (channels) done in one call; larger ones are split into in-order
# addmm's. MKL keeps reductions <= 432 in one thread (measured on AVX-512, float32/64).
MAX_REDUCTION = 256
# Pair rows gathered at once: keeps the gathered blocks well below glibc's 32 MB mmap
# threshold (fresh page faults cost more than the gather itself) and cache friendly.
GROUP_ROWS = 1 << 15


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _mm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    """``out = a @ b`` with reductions of at most MAX_REDUCTION per GEMM call."""
    red = a.shape[1]
    if red <= MAX_REDUCTION:
        torch.mm(a, b, out=out)
        return
    torch.mm(a[:, :MAX_REDUCTION], b[:MAX_REDUCTION], out=out)
    for s in range(MAX_REDUCTION, red, MAX_REDUCTION):
        out.addmm_(a[:, s:s + MAX_REDUCTION], b[s:s + MAX_REDUCTION])


def _chunked_tn(a: torch.Tensor, b: torch.Tensor, chunk: int) -> torch.Tensor:
    """(nc, P, Q) partial sums of ``a^T b`` over consecutive ``chunk``-row blocks.

    ``a`` (nc * chunk, P), ``b`` (nc * chunk, Q)."""
    nc = a.shape[0] // chunk
    return torch.bmm(a.view(nc, chunk, -1).transpose(1, 2), b.view(nc, chunk, -1))


def _pad_rows(a: torch.Tensor, rows: int) -> torch.Tensor:
    if a.shape[0] == rows:
        return a
    return torch.cat([a, a.new_zeros(rows - a.shape[0], *a.shape[1:])])


def tn_mm_det(a: torch.Tensor, b: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """``a^T b`` (P, Q) for ``a`` (R, P), ``b`` (R, Q), bitwise independent of thread count."""
    rows = max(1, -(-a.shape[0] // chunk)) * chunk
    part = _chunked_tn(_pad_rows(a, rows), _pad_rows(b, rows), chunk)  # (nc, P, Q)
    acc = part.new_zeros(1, part.shape[1] * part.shape[2])
    zeros = torch.zeros(part.shape[0], dtype=torch.int64, device=a.device)
    return acc.index_add_(0, zeros, part.view(part.shape[0], -1)).view(part.shape[1:])


def _weight_slices(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(Cout, kz, ky, kx, Cin) -> (K, Cin, Cout) contiguous."""
    cout, cin = weight.shape[0], weight.shape[-1]
    return weight.to(dtype).reshape(cout, -1, cin).permute(1, 2, 0).contiguous()


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, weight, bias, rulebook: Rulebook):
        dtype = _compute_dtype(features.dtype)
        x = features.to(dtype).contiguous()
        w = _weight_slices(weight, dtype)  # (K, Cin, Cout)
        cout = w.shape[2]
        out = x.new_zeros(rulebook.num_out + 1, cout)  # last row: sink of padding pairs
        if rulebook.identity_offset is not None and x.shape[0]:
            _mm(x, w[rulebook.identity_offset], out[: rulebook.num_out])
        if bias is not None:
            out[: rulebook.num_out] += bias.to(dtype)
        if rulebook.num_pairs:
            x_pad = _pad_rows(x, x.shape[0] + 1)
            for start, stop, segs in rulebook.groups(GROUP_ROWS):
                xg = x_pad.index_select(0, rulebook.in_rows[start:stop])
                yg = x.new_empty(stop - start, cout)
                for k, a, b in segs:
                    _mm(xg[a:b], w[k], yg[a:b])
                out.index_add_(0, rulebook.out_rows[start:stop], yg)
        ctx.rulebook = rulebook
        ctx.has_bias = bias is not None
        ctx.save_for_backward(features, weight)
        return out[: rulebook.num_out].to(features.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        features, weight = ctx.saved_tensors
        rb: Rulebook = ctx.rulebook
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        dtype = _compute_dtype(features.dtype)
        x = features.to(dtype).contiguous()
        w = _weight_slices(weight, dtype)  # (K, Cin, Cout)
        wt = w.transpose(1, 2).contiguous()  # (K, Cout, Cin)
        g = grad_out.to(dtype).contiguous()  # (M, Cout)
        k_vol, cin, cout = w.shape
        dx = x.new_zeros(rb.num_in + 1, cin) if need_x else None
        dw = x.new_zeros(k_vol, cin * cout) if need_w else None
        if rb.identity_offset is not None and x.shape[0]:
            if need_x:
                _mm(g, wt[rb.identity_offset], dx[: rb.num_in])
            if need_w:
                dw[rb.identity_offset] += tn_mm_det(x, g, rb.chunk).view(-1)
        if rb.num_pairs and (need_x or need_w):
            g_pad = _pad_rows(g, g.shape[0] + 1)
            x_pad = _pad_rows(x, x.shape[0] + 1) if need_w else None
            for start, stop, segs in rb.groups(GROUP_ROWS):
                gg = g_pad.index_select(0, rb.out_rows[start:stop])
                if need_x:
                    dxg = x.new_empty(stop - start, cin)
                    for k, a, b in segs:
                        _mm(gg[a:b], wt[k], dxg[a:b])
                    dx.index_add_(0, rb.in_rows[start:stop], dxg)
                if need_w:
                    xg = x_pad.index_select(0, rb.in_rows[start:stop])
                    part = _chunked_tn(xg, gg, rb.chunk)  # (nc, Cin, Cout)
                    c0, c1 = start // rb.chunk, stop // rb.chunk
                    dw.index_add_(0, rb.chunk_offsets[c0:c1], part.view(c1 - c0, -1))
        grad_x = dx[: rb.num_in].to(features.dtype) if need_x else None
        grad_w = None
        if need_w:
            grad_w = dw.view(k_vol, cin, cout).permute(2, 0, 1).reshape(weight.shape)
            grad_w = grad_w.to(weight.dtype)
        grad_b = None
        if need_b and ctx.has_bias:
            ones = g.new_ones(g.shape[0], 1)
            grad_b = tn_mm_det(ones, g, rb.chunk).view(-1).to(weight.dtype)
        return grad_x, grad_w, grad_b, None


def sparse_conv(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                rulebook: Rulebook) -> torch.Tensor:
    """Sparse convolution of (N, Cin) features with a (Cout, kz, ky, kx, Cin) weight.

    Returns (M, Cout) output features (rows as the rulebook's output sites)."""
    if features.shape[0] != rulebook.num_in:
        raise ValueError(f"{features.shape[0]} feature rows, rulebook expects {rulebook.num_in}")
    if weight.shape[-1] != features.shape[1]:
        raise ValueError(f"weight expects {weight.shape[-1]} input channels, "
                         f"features have {features.shape[1]}")
    return _SparseConvFunction.apply(features, weight, bias, rulebook)


class _SparseMaxPoolFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, rulebook: Rulebook):
        table = rulebook.neighbour_table()  # (M, K), num_in where empty
        x_pad = torch.cat([features, features.new_full((1, features.shape[1]), float("-inf"))])
        out = x_pad.new_full((rulebook.num_out, features.shape[1]), float("-inf"))
        arg = torch.full(out.shape, rulebook.num_in, dtype=torch.int64, device=out.device)
        for k in range(table.shape[1]):
            rows = table[:, k]
            v = x_pad.index_select(0, rows)
            better = v > out  # strict: the first maximal offset wins ties
            out = torch.where(better, v, out)
            arg = torch.where(better, rows[:, None].expand_as(arg), arg)
        ctx.save_for_backward(arg)
        ctx.num_in = rulebook.num_in
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        (arg,) = ctx.saved_tensors
        dx = grad_out.new_zeros(ctx.num_in + 1, grad_out.shape[1])
        dx.scatter_add_(0, arg, grad_out.contiguous())
        return dx[: ctx.num_in], None


def sparse_max_pool(features: torch.Tensor, rulebook: Rulebook) -> torch.Tensor:
    """Max over the active inputs of each output window: (N, C) -> (M, C)."""
    if features.shape[0] != rulebook.num_in:
        raise ValueError(f"{features.shape[0]} feature rows, rulebook expects {rulebook.num_in}")
    return _SparseMaxPoolFunction.apply(features, rulebook)
