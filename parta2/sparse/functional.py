"""Gather -> GEMM -> scatter kernels of the torch backend, with hand-written backward.

Shapes: N input rows, M output rows, Cin / Cout channels, K kernel offsets,
P rulebook pairs (see :mod:`parta2.sparse.rulebook`).

Forward, per group of rulebook pairs (whole offsets, <= 4 MB of rows):

1. gather the pairs' input rows (``index_select``);
2. one ``bmm`` over the group's ``chunk``-row blocks, each with its offset's
   ``W[k]`` (Cin, Cout) -- one call instead of one ``mm`` per offset, which
   matters when torch runs several threads;
3. scatter-add into the output rows as ``out.addmm_(S, y)`` with a cached 0/1
   sparse CSR matrix ``S`` (targets x pairs).

The submanifold centre offset is one dense ``x @ W[centre]``. Backward runs the
pairs the other way for the input gradient (for odd submanifold kernels on the
forward's own pairs with mirrored weights, so no second set of scatter
matrices) and reduces the weight gradient over the fixed ``chunk``-row blocks
with one ``bmm`` per group followed by an in-order ``index_add_``.

Two halves at once (:func:`parta2.intra_op.side_by_side`, with 2 or more threads on the
CPU): the forward sums the row groups in two halves (:func:`_halving_cut`), each into its
own buffer, the second then added to the first; the backward computes the input gradient
and the weight gradient side by side.

Determinism (CPU): every GEMM reduces over at most ``MAX_REDUCTION`` (<= 256)
elements, which MKL never splits across threads; the CSR scatter sums each target
row in a fixed order in one thread; chunk partial sums are added in index order; the
forward's two halves are cut by the rulebook alone and summed in one order, on one
thread as on two. So outputs and gradients are bitwise identical for any
``torch.set_num_threads`` (tested for 1 vs 2 threads). On CUDA no such guarantee is made.

float16/bfloat16 features are computed in float32 and rounded once at the end.

GEMM precision (``gemm_dtype``): by default the GEMM operands are the compute dtype.
With ``gemm_dtype=torch.bfloat16`` the features, weights and output gradients enter the
GEMMs as bfloat16 (rounded once per convolution) and every GEMM result is widened to
float32 before anything adds it up: the scatter-adds, the reduction splits and the
weight-gradient chunk sums stay float32 -- mixed precision as ``torch.autocast`` does it,
but with float32 accumulation across kernel offsets. On CPUs with native bf16 dot
products (AVX512-BF16, AMX) a bf16 GEMM of these shapes is 4-7x faster than float32
(benchmarks/RESULTS.md); elsewhere oneDNN emulates it, slower than float32.
"""

from __future__ import annotations

import torch

from parta2.intra_op import at_most, side_by_side

from .rulebook import Rulebook

__all__ = ["sparse_conv", "sparse_max_pool"]

# Largest GEMM reduction (channels) done in one call; larger ones are split into in-order
# addmm's. MKL keeps reductions <= 432 in one thread (measured on AVX-512, float32/64).
MAX_REDUCTION = 256
# Elements per gathered block (4 MB in float32): keeps every temporary below glibc's 32 MB
# mmap threshold, above which each allocation is fresh pages (the page faults cost more than
# the gather itself).
GROUP_ELEMENTS = 1 << 20


#: Intra-op threads of a convolution with bf16 GEMMs on the CPU (``None``: torch's setting).
#: Its GEMMs go in power-of-two pieces (:func:`_widened_bmm`) too small to share between two
#: threads, and every gather, cast and scatter around them grew on 2 threads: the bf16 UNet
#: forward of bench_sparse took 517 ms on 2 threads against 485 on 1, forward + backward
#: 1273 against 870, and the demo model's UNet at inference 243 against 154 ms (AMD Zen 5,
#: passive OpenMP; benchmarks/RESULTS.md). The engine is bitwise thread-independent, so
#: this changes the time only. float32 GEMMs keep torch's setting (they gained 2-6 %).
#: Either way the two halves of :func:`parta2.intra_op.side_by_side` split torch's count
#: between them (one thread each on two), each capped so.
BF16_THREADS: int | None = 1


def _gemm_threads(gemm_dtype: torch.dtype | None, device: torch.device):
    """``BF16_THREADS`` intra-op threads inside the block for bf16 GEMMs on the CPU."""
    return at_most(BF16_THREADS if gemm_dtype == torch.bfloat16 else None, device)


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _pow2_pieces(n: int) -> list[tuple[int, int]]:
    """``(start, size)`` pieces of ``range(n)`` with power-of-two sizes (the binary digits of
    ``n``, largest first)."""
    pieces, start = [], 0
    for bit in reversed(range(n.bit_length())):
        if n >> bit & 1:
            pieces.append((start, 1 << bit))
            start += 1 << bit
    return pieces


def _widened_bmm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    """``out (B, R, C) = a (B, R, K) @ b (B, K, C)`` for ``a``, ``b`` of a lower precision than
    ``out`` (bf16 GEMMs): reductions of at most MAX_REDUCTION per call, each result widened to
    ``out.dtype`` before it is summed.

    Low-precision GEMMs run oneDNN kernels compiled per shape (~25 ms each on first use,
    then cached), so the batch -- or with B = 1 the rows -- goes in power-of-two pieces: the
    sizes of new frames then reuse a few dozen shapes instead of compiling one per call."""
    red = a.shape[2]
    by_rows = a.shape[0] == 1
    for p0, n in _pow2_pieces(a.shape[1] if by_rows else a.shape[0]):
        if by_rows:
            ap, bp, op = a[:, p0:p0 + n], b, out[:, p0:p0 + n]
        else:
            ap, bp, op = a[p0:p0 + n], b[p0:p0 + n], out[p0:p0 + n]
        for s in range(0, red, MAX_REDUCTION):
            part = torch.bmm(ap[:, :, s:s + MAX_REDUCTION], bp[:, s:s + MAX_REDUCTION])
            op.copy_(part) if s == 0 else op.add_(part)
    if red == 0:
        out.zero_()


def _mm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    """``out = a @ b`` with reductions of at most MAX_REDUCTION per GEMM call; ``a``, ``b``
    may be of a lower precision than ``out`` (:func:`_widened_bmm`)."""
    if a.dtype != out.dtype:
        _widened_bmm(a[None], b[None], out[None])
        return
    red = a.shape[1]
    if red <= MAX_REDUCTION:
        torch.mm(a, b, out=out)
        return
    torch.mm(a[:, :MAX_REDUCTION], b[:MAX_REDUCTION], out=out)
    for s in range(MAX_REDUCTION, red, MAX_REDUCTION):
        out.addmm_(a[:, s:s + MAX_REDUCTION], b[s:s + MAX_REDUCTION])


def _bmm(a: torch.Tensor, b: torch.Tensor, acc: torch.dtype | None = None) -> torch.Tensor:
    """``a @ b`` (batched) with reductions of at most MAX_REDUCTION per GEMM call, in ``acc``
    (default ``a.dtype``; a wider one: :func:`_widened_bmm`)."""
    if acc is not None and acc != a.dtype:
        out = torch.empty(a.shape[0], a.shape[1], b.shape[2], dtype=acc, device=a.device)
        _widened_bmm(a, b, out)
        return out
    red = a.shape[2]
    if red <= MAX_REDUCTION:
        return torch.bmm(a, b)
    out = torch.bmm(a[:, :, :MAX_REDUCTION], b[:, :MAX_REDUCTION])
    for s in range(MAX_REDUCTION, red, MAX_REDUCTION):
        out.baddbmm_(a[:, :, s:s + MAX_REDUCTION], b[:, s:s + MAX_REDUCTION])
    return out


def _chunked_tn(a: torch.Tensor, b: torch.Tensor, chunk: int,
                acc: torch.dtype | None = None) -> torch.Tensor:
    """(nc, P, Q) partial sums of ``a^T b`` over consecutive ``chunk``-row blocks, in ``acc``
    (default ``a.dtype``).

    ``a`` (nc * chunk, P), ``b`` (nc * chunk, Q)."""
    nc = a.shape[0] // chunk
    return _bmm(a.view(nc, chunk, -1).transpose(1, 2), b.view(nc, chunk, -1), acc)


def tn_mm_det(a: torch.Tensor, b: torch.Tensor, chunk: int = 256,
              acc: torch.dtype | None = None) -> torch.Tensor:
    """``a^T b`` (P, Q) for ``a`` (R, P), ``b`` (R, Q), bitwise independent of thread count:
    partial products over consecutive ``chunk``-row blocks, summed in block order (in
    ``acc``, default ``a.dtype``)."""
    rows, p, q = a.shape[0], a.shape[1], b.shape[1]
    full = rows // chunk * chunk
    parts = []
    if full:
        parts.append(_chunked_tn(a[:full], b[:full], chunk, acc).view(-1, p * q))  # (nc, P*Q)
    if rows > full or not full:  # remainder < chunk rows (in ``acc``: few rows, any count)
        rest_a, rest_b = a[full:], b[full:]
        if acc is not None:
            rest_a, rest_b = rest_a.to(acc), rest_b.to(acc)
        parts.append((rest_a.t() @ rest_b).view(1, p * q))
    part = torch.cat(parts) if len(parts) > 1 else parts[0]
    order = torch.zeros(part.shape[0], dtype=torch.int64, device=a.device)
    return part.new_zeros(1, p * q).index_add_(0, order, part).view(p, q)


def _weight_slices(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(Cout, kz, ky, kx, Cin) -> (K, Cin, Cout) contiguous."""
    cout, cin = weight.shape[0], weight.shape[-1]
    return weight.to(dtype).reshape(cout, -1, cin).permute(1, 2, 0).contiguous()


def _halving_cut(groups: list, centre_rows: int) -> int:
    """The first group of the forward's second partial sum: groups ``[0, cut)`` and the
    ``centre_rows`` of the submanifold centre make up about half of all rows (``len(groups)``:
    one group, no second sum). It depends on the rulebook alone, so the sums, and their
    rounding, are the same for any thread count."""
    if len(groups) < 2:
        return len(groups)
    sizes = [stop - start for start, stop, _ in groups]
    total, acc, cut = centre_rows + sum(sizes), centre_rows, 0
    while cut < len(groups) and 2 * (acc + sizes[cut]) <= total + sizes[cut]:
        acc += sizes[cut]
        cut += 1
    return cut


def _group_rows(rb: Rulebook, channels: int) -> int:
    """Pair rows per group: blocks of <= GROUP_ELEMENTS elements, a multiple of the chunk."""
    rows = max(rb.chunk, GROUP_ELEMENTS // max(channels, 1))
    return rows // rb.chunk * rb.chunk


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, weight, bias, rulebook: Rulebook, gemm_dtype):
        # The engine picks its own compute dtype (_compute_dtype: float32 for half inputs);
        # under autocast its GEMMs would be lowered to half while the accumulators stay float32.
        threads = torch.get_num_threads()  # shared by the two halves (side_by_side)
        with torch.autocast(features.device.type, enabled=False), \
                _gemm_threads(gemm_dtype, features.device):
            return _SparseConvFunction._forward(ctx, features, weight, bias, rulebook,
                                                gemm_dtype, threads)

    @staticmethod
    def _forward(ctx, features, weight, bias, rulebook: Rulebook, gemm_dtype, threads):
        rb = rulebook
        dtype = _compute_dtype(features.dtype)
        gdt = dtype if gemm_dtype is None else gemm_dtype
        x = features.to(dtype).contiguous()
        xq = x.to(gdt)  # the GEMM operand (x itself unless bf16 GEMMs)
        w = _weight_slices(weight, gdt)  # (K, Cin, Cout)
        cin, cout = w.shape[1], w.shape[2]
        max_rows = _group_rows(rb, max(cin, cout))
        groups = rb.groups(max_rows) if rb.num_pairs else []
        scatter = rb.scatter_matrices(max_rows, "out", dtype) if groups else []
        centre = rb.identity_offset is not None and x.shape[0] > 0
        ch = rb.chunk

        def add_pairs(target: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
            """target[out_rows] += x[in_rows] @ W[k] over the pairs of groups lo..hi-1."""
            for (start, stop, _), s_out in zip(groups[lo:hi], scatter[lo:hi]):
                xg = xq.index_select(0, rb.in_rows[start:stop])
                wc = w.index_select(0, rb.chunk_offsets[start // ch:stop // ch])  # (nc,Cin,Cout)
                yg = _bmm(xg.view((stop - start) // ch, ch, cin), wc, dtype).view(stop - start, cout)
                target.addmm_(s_out, yg)  # padding pairs left out
            return target

        def first_sum(hi: int) -> torch.Tensor:
            """The centre offset, the bias and groups 0..hi-1."""
            if centre:
                out = x.new_empty(rb.num_out, cout)
                _mm(xq, w[rb.identity_offset], out)
            else:
                out = x.new_zeros(rb.num_out, cout)
            if bias is not None:
                out += bias.to(dtype)
            return add_pairs(out, 0, hi)

        cut = _halving_cut(groups, x.shape[0] if centre else 0)
        if cut == len(groups):
            out = first_sum(cut)
        else:  # two partial sums, added in this order whatever the thread count
            out, rest = side_by_side(
                lambda: first_sum(cut),
                lambda: add_pairs(x.new_zeros(rb.num_out, cout), cut, len(groups)),
                x.device, threads)
            out += rest
        ctx.rulebook = rb
        ctx.gemm_dtype = gemm_dtype
        ctx.has_bias = bias is not None
        ctx.save_for_backward(features, weight)
        return out.to(features.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        threads = torch.get_num_threads()
        with torch.autocast(grad_out.device.type, enabled=False), \
                _gemm_threads(ctx.gemm_dtype, grad_out.device):
            return _SparseConvFunction._backward(ctx, grad_out, threads)

    @staticmethod
    def _backward(ctx, grad_out, threads):
        features, weight = ctx.saved_tensors
        rb: Rulebook = ctx.rulebook
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        dtype = _compute_dtype(features.dtype)
        gdt = dtype if ctx.gemm_dtype is None else ctx.gemm_dtype
        x = features.to(dtype).contiguous().to(gdt)  # GEMM operands from here on
        w = _weight_slices(weight, gdt)  # (K, Cin, Cout)
        wt = w.transpose(1, 2).contiguous()  # (K, Cout, Cin)
        g32 = grad_out.to(dtype).contiguous()  # (M, Cout)
        g = g32.to(gdt)
        k_vol, cin, cout = w.shape
        has_centre = rb.identity_offset is not None and x.shape[0] > 0
        max_rows = _group_rows(rb, max(cin, cout))
        groups = rb.groups(max_rows) if rb.num_pairs else []
        ch = rb.chunk
        if rb.symmetric:
            # Offset k's pairs reversed are offset K-1-k's (odd submanifold kernels): the
            # transposed problem runs on the forward's own pairs and scatter matrices, with
            # the mirrored weights -- no input-side scatter matrices to build.
            rows_g, rows_x, side = rb.in_rows, rb.out_rows, "out"
        else:
            rows_g, rows_x, side = rb.out_rows, rb.in_rows, "in"

        def offsets(start: int, stop: int) -> torch.Tensor:
            offs = rb.chunk_offsets[start // ch:stop // ch]
            return (k_vol - 1) - offs if rb.symmetric else offs

        def input_grad() -> torch.Tensor:
            if has_centre:
                dx = g32.new_empty(rb.num_in, cin)
                _mm(g, wt[rb.identity_offset], dx)
            else:
                dx = g32.new_zeros(rb.num_in, cin)
            if groups:
                scatter = rb.scatter_matrices(max_rows, side, dtype)
                for (start, stop, _), s_in in zip(groups, scatter):
                    gg = g.index_select(0, rows_g[start:stop])  # (rows, Cout)
                    wk = wt.index_select(0, offsets(start, stop))
                    dxg = _bmm(gg.view((stop - start) // ch, ch, cout), wk, dtype)
                    dx.addmm_(s_in, dxg.view(stop - start, cin))  # dx[rows] += dxg
            return dx

        def centre_weight_grad() -> torch.Tensor | None:
            return tn_mm_det(x, g, ch, dtype).view(-1) if has_centre else None

        def weight_grad(pads: list[torch.Tensor]) -> torch.Tensor:
            """The weight gradient of the pairs (the centre offset's row left zero)."""
            dw = g32.new_zeros(k_vol, cin * cout)
            for (start, stop, _), pad in zip(groups, pads):
                gg = g.index_select(0, rows_g[start:stop]).index_fill_(0, pad, 0)  # no padding
                xg = x.index_select(0, rows_x[start:stop])
                part = _chunked_tn(xg, gg, ch, dtype)  # (nc, Cin, Cout)
                dw.index_add_(0, offsets(start, stop), part.view(-1, cin * cout))
            return dw

        dx = dw = centre = None
        if need_x and need_w:  # independent: the input gradient (and the centre offset's
            # weight gradient) here, the pairs' weight gradient beside it
            pads = rb.padding_positions(max_rows) if groups else []
            (dx, centre), dw = side_by_side(lambda: (input_grad(), centre_weight_grad()),
                                            lambda: weight_grad(pads), g.device, threads)
        elif need_x:
            dx = input_grad()
        elif need_w:
            dw = weight_grad(rb.padding_positions(max_rows) if groups else [])
            centre = centre_weight_grad()
        if centre is not None:  # no pair has the centre offset: its row is still zero
            dw[rb.identity_offset] = centre
        grad_x = dx.to(features.dtype) if need_x else None
        grad_w = None
        if need_w:
            grad_w = dw.view(k_vol, cin, cout).permute(2, 0, 1).reshape(weight.shape)
            grad_w = grad_w.to(weight.dtype)
        grad_b = None
        if need_b and ctx.has_bias:
            ones = g32.new_ones(g32.shape[0], 1)
            grad_b = tn_mm_det(ones, g32, rb.chunk).view(-1).to(weight.dtype)
        return grad_x, grad_w, grad_b, None, None


def sparse_conv(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                rulebook: Rulebook, gemm_dtype: torch.dtype | None = None) -> torch.Tensor:
    """Sparse convolution of (N, Cin) features with a (Cout, kz, ky, kx, Cin) weight.

    ``gemm_dtype``: ``None`` (GEMMs in the compute dtype) or ``torch.bfloat16`` (bf16 GEMM
    operands, float32 sums; module docstring). Returns (M, Cout) output features (rows as
    the rulebook's output sites), in the dtype of ``features``."""
    if gemm_dtype is not None and gemm_dtype != torch.bfloat16:
        raise ValueError(f"gemm_dtype must be None or torch.bfloat16, got {gemm_dtype}")
    if features.shape[0] != rulebook.num_in:
        raise ValueError(f"{features.shape[0]} feature rows, rulebook expects {rulebook.num_in}")
    if weight.shape[-1] != features.shape[1]:
        raise ValueError(f"weight expects {weight.shape[-1]} input channels, "
                         f"features have {features.shape[1]}")
    if gemm_dtype is not None and _compute_dtype(features.dtype) != torch.float32:
        gemm_dtype = None  # float64 stays float64
    return _SparseConvFunction.apply(features, weight, bias, rulebook, gemm_dtype)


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
