"""Rulebooks: which input site feeds which output site through which kernel offset.

Shapes: N input sites, M output sites, K = kz * ky * kx kernel offsets, P pairs.

Kernel offset ``k = (iz * ky + iy) * kx + ix`` is the weight slice
``weight[:, iz, iy, ix, :]`` (layout in :mod:`parta2.sparse.modules`).

* Submanifold (``SubMConv3d``): outputs = inputs; input ``j`` feeds output ``i``
  through offset ``k`` when ``coord_j = coord_i + (iz, iy, ix) - kernel // 2``.
  Found by ``torch.searchsorted`` over the sorted linear keys of the sites, one
  search per (iz, iy) row of the kernel: the sites at ``x - kx//2 ... x + kx//2``
  are consecutive in key order, so the kx neighbours of a row are read off by
  walking from the search position (a loop over kx, not over sites). For odd
  kernels only the offsets before the centre are searched; the others are the
  same pairs mirrored. The centre offset (every site to itself) is not listed
  (``identity_offset``): the convolution applies it as one dense matmul.
* Strided (``SparseConv3d``, ``SparseMaxPool3d``): input at ``c`` feeds output
  ``o = (c + padding - (iz, iy, ix)) / stride`` when that is integral and inside
  the output grid; the output sites are the ``torch.unique`` (sorted by
  ``(b, z, y, x)``) of all such ``o`` -- exactly the dense receptive field of the
  active inputs.

Pairs are grouped by offset and every group is padded (``pad`` mask) to a
multiple of ``chunk`` rows, so that weight gradients reduce over fixed-size
chunks in a fixed order (thread-count independent; see
:mod:`parta2.sparse.functional`). Padding pairs point at row 0: the kernels
gather them, leave them out of every scatter and zero them before the
weight-gradient reduction. Rows are int32 (half the memory; ``index_select``
and the CSR scatter take int32 indices).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from parta2.intra_op import at_most

from .tensor import SparseTensor

__all__ = ["Rulebook", "triple", "subm_rulebook", "conv_rulebook"]

# Rows per weight-gradient chunk: GEMM reductions of <= 256 rows are never split across
# threads by MKL (measured: splits start between 432 and 864), so each chunk's partial sum is
# bitwise the same for any thread count. Small rulebooks use smaller chunks (less padding).
MAX_CHUNK = 256
MIN_CHUNK = 16

#: Intra-op threads while a rulebook (and its scatter matrices) is built on the CPU; ``None``:
#: torch's setting. Building is many small index ops (sorts, searches, ``nonzero``, cumsums),
#: for which waking a second thread costs more than it saves: the subm + strided rulebooks of
#: an 18k-site scan took 13.0 ms on 1 thread and 18.9 ms on 2, their scatter matrices 0.6 vs
#: 1.6 ms (AMD EPYC Zen 5, OpenMP passive, medians of 7; benchmarks/RESULTS.md).
BUILD_THREADS: int | None = 1


def _build_threads(device: torch.device):
    """``BUILD_THREADS`` intra-op threads inside the block (CPU tensors only)."""
    return at_most(BUILD_THREADS, device)


def triple(value: int | Sequence[int], name: str) -> tuple[int, int, int]:
    """``k`` or ``(kz, ky, kx)`` -> a 3-tuple of ints."""
    if isinstance(value, int):
        return (value, value, value)
    out = tuple(int(v) for v in value)
    if len(out) != 3:
        raise ValueError(f"{name} must be an int or 3 ints (z, y, x), got {value!r}")
    return out  # type: ignore[return-value]


@dataclass
class Rulebook:
    """Input/output row pairs of one sparse convolution, grouped by kernel offset.

    Attributes:
        in_rows: (P,) int32 input row of each pair (padding pairs: 0).
        out_rows: (P,) int32 output row of each pair (padding pairs: 0).
        pad: (P,) bool, True for the padding pairs.
        segments: ``(offset, start, stop)`` per non-empty offset group (``stop - start`` is a
            multiple of ``chunk``); Python ints.
        chunk: rows per weight-gradient chunk.
        chunk_offsets: (P // chunk,) int64 kernel offset of each chunk.
        num_in, num_out: N and M.
        kernel_size: ``(kz, ky, kx)``.
        identity_offset: offset that maps every site to itself and is *not* listed (submanifold
            convolutions, N == M), or ``None``.
        symmetric: offset k's pairs reversed are offset K-1-k's (odd submanifold kernels).
    """

    in_rows: torch.Tensor
    out_rows: torch.Tensor
    pad: torch.Tensor
    segments: list[tuple[int, int, int]]
    chunk: int
    chunk_offsets: torch.Tensor
    num_in: int
    num_out: int
    kernel_size: tuple[int, int, int]
    identity_offset: int | None = None
    symmetric: bool = False
    _groups: dict = field(default_factory=dict, repr=False)
    _tables: dict = field(default_factory=dict, repr=False)
    # Scatter matrices, shared with the transposed rulebook (``_flipped``: sides swapped).
    _scatter: dict = field(default_factory=dict, repr=False)
    _flipped: bool = False

    @property
    def kernel_volume(self) -> int:
        kz, ky, kx = self.kernel_size
        return kz * ky * kx

    @property
    def num_pairs(self) -> int:
        """Listed pairs including padding (the identity offset not counted)."""
        return self.in_rows.numel()

    def transposed(self) -> Rulebook:
        """The rulebook of the inverse convolution: every pair reversed (M inputs, N outputs)."""
        if self.identity_offset is not None:
            raise ValueError("a submanifold rulebook has no inverse")
        return Rulebook(self.out_rows, self.in_rows, self.pad, self.segments, self.chunk,
                        self.chunk_offsets, self.num_out, self.num_in, self.kernel_size,
                        _groups=self._groups, _scatter=self._scatter,
                        _flipped=not self._flipped)

    def groups(self, max_rows: int) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
        """Consecutive segments packed into row groups of <= ``max_rows`` rows (one segment may
        exceed it): ``(start, stop, [(offset, a, b) relative to start])``."""
        cached = self._groups.get(max_rows)
        if cached is not None:
            return cached
        out: list = []
        cur: list = []
        g_start = g_stop = 0
        for off, s, e in self.segments:
            if cur and e - g_start > max_rows:
                out.append((g_start, g_stop, cur))
                cur = []
            if not cur:
                g_start = s
            cur.append((off, s - g_start, e - g_start))
            g_stop = e
        if cur:
            out.append((g_start, g_stop, cur))
        self._groups[max_rows] = out
        return out

    def padding_positions(self, max_rows: int) -> list[torch.Tensor]:
        """Per row group of :meth:`groups`: positions (relative to the group) of padding pairs."""
        key = ("pad", max_rows)
        cached = self._tables.get(key)
        if cached is None:
            cached = [self.pad[start:stop].nonzero().squeeze(1)
                      for start, stop, _ in self.groups(max_rows)]
            self._tables[key] = cached
        return cached

    def scatter_matrices(self, max_rows: int, side: str, dtype: torch.dtype) -> list:
        """Per row group of :meth:`groups`: a sparse CSR (targets, group rows) 0/1 matrix that
        sums the group's pair rows into their output rows (``side="out"``, M targets) or input
        rows (``side="in"``, N targets); padding pairs are left out.

        ``target.addmm_(S, values)`` is the scatter-add: row-parallel (each target row sums its
        pairs in a fixed order), so deterministic, and ~1.5x faster than ``index_add_`` on the
        CPU, which radix-sorts its index on every call."""
        # "out" of a transposed rulebook is "in" of the original: one cache for both.
        physical = {"out": "in", "in": "out"}[side] if self._flipped else side
        key = (max_rows, physical, dtype)
        cached = self._scatter.get(key)
        if cached is not None:
            return cached
        rows = self.out_rows if side == "out" else self.in_rows
        n_target = self.num_out if side == "out" else self.num_in
        with _build_threads(rows.device):
            mats = self._build_scatter(rows, n_target, max_rows, dtype)
        self._scatter[key] = mats
        return mats

    def _build_scatter(self, rows: torch.Tensor, n_target: int, max_rows: int,
                       dtype: torch.dtype) -> list:
        mats = []
        for start, stop, _ in self.groups(max_rows):
            r = rows[start:stop].masked_fill(self.pad[start:stop], n_target)
            order = torch.argsort(r, stable=True)  # padding (= n_target) sorts last
            counts = torch.bincount(r, minlength=n_target + 1)[:n_target]
            crow = torch.zeros(n_target + 1, dtype=torch.int32, device=r.device)
            torch.cumsum(counts, 0, out=crow[1:])
            nnz = int(crow[-1])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
                mats.append(torch.sparse_csr_tensor(
                    crow, order[:nnz].int(), torch.ones(nnz, dtype=dtype, device=r.device),
                    size=(n_target, stop - start)))
        return mats

    def neighbour_table(self) -> torch.Tensor:
        """(M, K) int64: input row feeding output ``m`` through offset ``k``, else ``num_in``.

        Strided rulebooks only (at most one input per output and offset)."""
        table = self._tables.get("nbr")
        if table is None:
            k = self.kernel_volume
            real = ~self.pad
            offsets = self.chunk_offsets.repeat_interleave(self.chunk)[real]  # (P_real,)
            table = torch.full((self.num_out * k,), self.num_in, dtype=torch.int64,
                               device=self.in_rows.device)
            table.index_put_((self.out_rows[real].long() * k + offsets,),
                             self.in_rows[real].long())
            table = table.view(self.num_out, k)
            self._tables["nbr"] = table
        return table


def _choose_chunk(counts: list[int]) -> int:
    nonzero = [c for c in counts if c > 0]
    if not nonzero:
        return MIN_CHUNK
    mean = sum(nonzero) / len(nonzero)
    chunk = MIN_CHUNK
    while chunk < MAX_CHUNK and chunk < mean:
        chunk *= 2
    return chunk


def _assemble(counts: list[int], rows_in: torch.Tensor, rows_out: torch.Tensor,
              seg_offsets: list[int], num_in: int, num_out: int,
              kernel_size: tuple[int, int, int], identity_offset: int | None) -> Rulebook:
    """Pack pairs (consecutive runs of ``counts[s]`` pairs per segment ``s``, whose kernel offset
    is ``seg_offsets[s]``) into chunk-padded offset groups."""
    if max(num_in, num_out) >= 2**31:
        raise ValueError("more than 2**31 - 1 sites")
    device = rows_in.device
    chunk = _choose_chunk(counts)
    segments, chunk_off, parts_in, parts_out, parts_pad = [], [], [], [], []
    pos = src = 0
    for c, off in zip(counts, seg_offsets):
        if not c:
            continue
        p = (c + chunk - 1) // chunk * chunk
        segments.append((off, pos, pos + p))
        chunk_off += [off] * (p // chunk)
        parts_in.append(rows_in[src:src + c])
        parts_out.append(rows_out[src:src + c])
        parts_pad.append((c, p - c))
        pos += p
        src += c
    if not segments:
        empty = torch.zeros(0, dtype=torch.int32, device=device)
        return Rulebook(empty, empty, empty.bool(), [], chunk, empty.long(), num_in, num_out,
                        kernel_size, identity_offset)
    zeros = torch.zeros(chunk, dtype=torch.int32, device=device)
    ins, outs = [], []
    for a, b, (_, extra) in zip(parts_in, parts_out, parts_pad):
        ins += [a.int(), zeros[:extra]] if extra else [a.int()]
        outs += [b.int(), zeros[:extra]] if extra else [b.int()]
    lengths = torch.tensor([v for c, extra in parts_pad for v in (c, extra)], device=device)
    pad = torch.tensor([False, True], device=device).repeat(len(parts_pad))
    return Rulebook(torch.cat(ins), torch.cat(outs), pad.repeat_interleave(lengths), segments,
                    chunk, torch.tensor(chunk_off, dtype=torch.int64, device=device), num_in,
                    num_out, kernel_size, identity_offset)


def _coords(x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N,) batch and (N, 3) zyx int64 coordinates, range-checked once per index set."""
    idx = x.indices.long()
    if not x._site_tables.get("checked"):
        if idx.numel():
            lo = idx.amin(0)
            hi = idx.amax(0)
            limits = (x.batch_size, *x.spatial_shape)
            if bool((lo < 0).any()) or any(int(h) >= m for h, m in zip(hi.tolist(), limits)):
                raise ValueError(
                    f"indices out of range: min {lo.tolist()}, max {hi.tolist()} for "
                    f"batch_size {x.batch_size} and spatial_shape {x.spatial_shape}"
                )
        x._site_tables["checked"] = True
    return idx[:, 0], idx[:, 1:]


def _site_keys(x: SparseTensor, pad: tuple[int, int, int]):
    """Linear keys of the sites in a grid padded by ``pad`` on both sides of each axis.

    Returns ``(keys (N,), sorted_keys (N,), order (N,), (Dp, Hp, Wp))``; cached on ``x``.
    Neighbour queries up to ``pad`` away land on padding cells (never active), so they need
    no bounds check."""
    cached = x._site_tables.get(pad)
    if cached is not None:
        return cached
    b, c = _coords(x)
    dp, hp, wp = (s + 2 * p for s, p in zip(x.spatial_shape, pad))
    keys = ((b * dp + c[:, 0] + pad[0]) * hp + c[:, 1] + pad[1]) * wp + c[:, 2] + pad[2]
    sorted_keys, order = torch.sort(keys)
    if sorted_keys.numel() > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise ValueError("duplicate site indices: every (b, z, y, x) must be unique")
    cached = (keys, sorted_keys, order, (dp, hp, wp))
    x._site_tables[pad] = cached
    return cached


def subm_rulebook(x: SparseTensor, kernel_size: tuple[int, int, int]) -> Rulebook:
    """Rulebook of a submanifold convolution on the sites of ``x`` (outputs = inputs)."""
    with _build_threads(x.indices.device):
        return _subm_rulebook(x, kernel_size)


def _subm_rulebook(x: SparseTensor, kernel_size: tuple[int, int, int]) -> Rulebook:
    kz, ky, kx = kernel_size
    n = x.indices.shape[0]
    k_vol = kz * ky * kx
    half = (kz // 2, ky // 2, kx // 2)
    centre = (half[0] * ky + half[1]) * kx + half[2]
    odd = kz % 2 == 1 and ky % 2 == 1 and kx % 2 == 1
    device = x.indices.device
    if n == 0 or k_vol == 1:
        empty = torch.zeros(0, dtype=torch.int32, device=device)
        return Rulebook(empty, empty, empty.bool(), [], MIN_CHUNK, empty.long(), n, n,
                        kernel_size, centre)
    keys, sorted_keys, order, (_, hp, wp) = _site_keys(x, half)

    # Kernel rows (iz, iy) to search, with the number of x offsets used from each.
    rows: list[tuple[int, int, int]] = []
    for iz in range(kz):
        for iy in range(ky):
            base = (iz * ky + iy) * kx
            width = kx if not odd else min(kx, centre - base)
            if width > 0:
                rows.append((iz, iy, width))
    row_delta = torch.tensor(
        [((iz - half[0]) * hp + (iy - half[1])) * wp - half[2] for iz, iy, _ in rows],
        dtype=torch.int64, device=device)
    query = keys[None, :] + row_delta[:, None]  # (R, N): key of the first x neighbour
    pos = torch.searchsorted(sorted_keys, query)
    widths = torch.tensor([w for _, _, w in rows], device=device)
    cands, hits = [], []
    taken = torch.zeros_like(pos)
    for j in range(kx):
        cand = (pos + taken).clamp_(max=n - 1)
        hit = sorted_keys.index_select(0, cand.view(-1)).view_as(cand) == query + j
        hit &= (widths > j)[:, None]
        taken += hit
        if not odd and j == half[2]:
            hit = hit.clone()
            hit[rows.index((half[0], half[1], kx))] = False  # the centre: every site itself
        cands.append(cand)
        hits.append(hit)
    hit = torch.stack(hits, 1).view(len(rows) * kx, n)  # (R * kx, N), row = searched offset
    cand = torch.stack(cands, 1).view(-1)
    counts = hit.sum(1).tolist()
    nz = hit.view(-1).nonzero().squeeze(1)  # sorted by (searched offset, output row)
    out_row = nz % n
    in_row = order.index_select(0, cand.index_select(0, nz))
    offsets = [(iz * ky + iy) * kx + j for iz, iy, _ in rows for j in range(kx)]
    if odd:
        # Offset k pairs (j -> i) are offset K-1-k pairs (i -> j).
        in_row, out_row = torch.cat([in_row, out_row]), torch.cat([out_row, in_row])
        counts = counts + counts
        offsets = offsets + [k_vol - 1 - k for k in offsets]
    rb = _assemble(counts, in_row, out_row, offsets, n, n, kernel_size, centre)
    rb.symmetric = odd
    return rb


@functools.lru_cache(maxsize=32)
def _offset_table(kernel_size: tuple[int, int, int], device: torch.device) -> torch.Tensor:
    """(K, 2**(kz+ky+kx)) bool: offset k is valid for the per-axis validity bit code."""
    kz, ky, kx = kernel_size
    codes = torch.arange(1 << (kz + ky + kx), device=device)
    bz = (codes[:, None] >> (ky + kx + torch.arange(kz, device=device))) & 1
    by = (codes[:, None] >> (kx + torch.arange(ky, device=device))) & 1
    bx = (codes[:, None] >> torch.arange(kx, device=device)) & 1
    table = bz[:, :, None, None] & by[:, None, :, None] & bx[:, None, None, :]
    return table.reshape(codes.numel(), -1).t().contiguous().bool()


def _valid_pairs(valids: list[torch.Tensor], kernel_size: tuple[int, int, int]) -> torch.Tensor:
    """(P, 2) (offset, input row) of every valid pair, sorted, from per-axis (N, k_d) masks."""
    n = valids[0].shape[0]
    if sum(kernel_size) <= 15:
        # One gather from a table indexed by the per-axis validity bits (much faster than
        # broadcasting (N, kz, ky, kx) masks).
        code = None
        shift = 0
        for v, k in zip(reversed(valids), reversed(kernel_size)):
            bits = (v.long() << torch.arange(k, device=v.device)).sum(1) << shift
            code = bits if code is None else code | bits
            shift += k
        valid_t = _offset_table(tuple(kernel_size), v.device).index_select(1, code)  # (K, N)
    else:
        valid = valids[0][:, :, None, None] & valids[1][:, None, :, None] \
            & valids[2][:, None, None, :]
        valid_t = valid.view(n, -1).t()
    return valid_t.nonzero()


def conv_output_shape(spatial_shape, kernel_size, stride, padding) -> tuple[int, int, int]:
    """Dense output grid of a convolution: ``(S + 2p - k) // s + 1`` per axis."""
    out = tuple((s + 2 * p - k) // st + 1
                for s, k, st, p in zip(spatial_shape, kernel_size, stride, padding))
    if min(out) < 1:
        raise ValueError(
            f"kernel {kernel_size}, stride {stride}, padding {padding} leave no output "
            f"for spatial_shape {tuple(spatial_shape)}"
        )
    return out  # type: ignore[return-value]


def conv_rulebook(x: SparseTensor, kernel_size, stride, padding):
    """Rulebook, output indices (M, 4) (sorted by (b, z, y, x), dtype of ``x.indices``) and
    output spatial shape of a strided sparse convolution or pooling on ``x``."""
    with _build_threads(x.indices.device):
        return _conv_rulebook(x, kernel_size, stride, padding)


def _conv_rulebook(x: SparseTensor, kernel_size, stride, padding):
    out_shape = conv_output_shape(x.spatial_shape, kernel_size, stride, padding)
    n = x.indices.shape[0]
    k_vol = kernel_size[0] * kernel_size[1] * kernel_size[2]
    device = x.indices.device
    b, c = _coords(x)
    outs, valids = [], []
    for d in range(3):
        t = c[:, d, None] + padding[d] - torch.arange(kernel_size[d], device=device)[None]
        if stride[d] == 1:
            o, ok = t, t >= 0
        else:
            o = torch.div(t, stride[d], rounding_mode="floor")  # (N, k_d)
            ok = (t >= 0) & (t - o * stride[d] == 0)
        valids.append(ok & (o < out_shape[d]))
        outs.append(o)
    oz, oy, ox = out_shape
    kz, ky, kx = kernel_size
    nz = _valid_pairs(valids, kernel_size)  # (P, 2): (offset, input row), sorted
    seg, in_row = nz[:, 0], nz[:, 1]
    # output key of each pair from the per-axis output coordinates of its input and offset
    iz, iy, ix = seg // (ky * kx), (seg // kx) % ky, seg % kx
    pz = outs[0].view(-1).index_select(0, in_row * kz + iz)
    py = outs[1].view(-1).index_select(0, in_row * ky + iy)
    px = outs[2].view(-1).index_select(0, in_row * kx + ix)
    pair_key = ((b.index_select(0, in_row) * oz + pz) * oy + py) * ox + px
    out_keys, out_row = torch.unique(pair_key, sorted=True, return_inverse=True)
    plane = oy * ox
    batch = torch.div(out_keys, oz * plane, rounding_mode="floor")
    rem = out_keys - batch * (oz * plane)
    z = torch.div(rem, plane, rounding_mode="floor")
    rem = rem - z * plane
    y = torch.div(rem, ox, rounding_mode="floor")
    out_indices = torch.stack([batch, z, y, rem - y * ox], 1).to(x.indices.dtype)
    counts = torch.bincount(seg, minlength=k_vol).tolist()
    rb = _assemble(counts, in_row, out_row, list(range(k_vol)), n, out_keys.numel(),
                   kernel_size, None)
    return rb, out_indices, out_shape
