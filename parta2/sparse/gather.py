"""The ``"gather"`` sparse engine: neighbour tables and one GEMM per convolution.

Shapes: N input sites, M output sites, K = kz * ky * kx kernel offsets, Q queries.

Where the torch engine (:mod:`parta2.sparse.rulebook`) builds chunk-padded rulebooks with
Python-level bookkeeping (per-offset pair counts, CSR scatter matrices), this engine keeps
every step a fixed sequence of tensor operations whose sizes follow the data, so that
``torch.export`` and ONNX can capture a whole network (``parta2.export``):

* a **neighbour table** (M, K) holds, for output site ``m`` and offset ``k``, the row of the
  input site that feeds it, or N ("no site": a zero row appended to the features);
* a convolution is ``features[table]`` reshaped to (M, K * Cin) times the weight reshaped
  to (K * Cin, Cout): the sum over offsets happens inside one GEMM;
* tables are found by a :class:`SiteIndex`: a dense (cells,) table of site rows where
  the grid has at most ``DENSE_CELLS`` cells (one scatter, then gathers), otherwise
  :func:`lookup`, a search of query keys among the sorted site keys made of one sort of
  the keys and queries together and a cumulative sum (ONNX has no ``searchsorted``);
* output sites of a strided convolution are the sorted unique keys of every (input,
  offset) target, as in the torch engine, so both engines give the same sites in the same
  order. Features agree to float rounding (the sums run in another order).

Inference only: no rulebook is kept for a backward pass (autograd still works through
the gather and the GEMM, at the memory cost of the (M, K * Cin) gathered matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["lookup", "SiteIndex", "GatherSubM", "GatherConv", "subm_table",
           "strided_sites", "inverse_table", "table_conv", "table_max_pool", "DENSE_CELLS"]

#: Grids of at most this many cells (batch x D x H x W) get a dense int32 row table (64 MB
#: at most); larger ones (e.g. KITTI's first level, 92 M cells) the sort-based search.
DENSE_CELLS = 1 << 24


def lookup(sorted_keys: Tensor, order: Tensor, query: Tensor) -> Tensor:
    """Rows of the sites whose keys are ``query``.

    Args:
        sorted_keys: (N,) int64 site keys, ascending, unique.
        order: (N,) int64 site row of each sorted key.
        query: any shape, int64 keys; a negative key matches nothing.
    Returns:
        int64 of ``query``'s shape: the row of the site with that key, or N where none has it.
    """
    n = sorted_keys.shape[0]
    q = query.reshape(-1)
    nq = q.shape[0]
    # Sort 2 * key + 1 with 2 * query: each query lands before the keys equal to it, so the
    # keys sorted before a query are exactly the keys < query (``searchsorted(side="left")``),
    # and no order depends on a sort's tie rule (ONNX's TopK sorts).
    perm = torch.sort(torch.cat([q * 2, sorted_keys * 2 + 1])).indices
    keys_before = torch.cumsum((perm >= nq).to(torch.int64), 0)
    where = torch.empty_like(perm).scatter_(0, perm, torch.arange(perm.shape[0],
                                                                  device=perm.device))
    left = keys_before.index_select(0, where[:nq])  # (Q,) in [0, N]
    ext_keys = torch.cat([sorted_keys, sorted_keys.new_full((1,), -1)])
    ext_rows = torch.cat([order, order.new_full((1,), n)])
    hit = ext_keys.index_select(0, left) == q
    rows = torch.where(hit, ext_rows.index_select(0, left), torch.full_like(left, n))
    return rows.view(query.shape)


def _linear(b: Tensor, zyx: Tensor, shape: tuple[int, int, int]) -> Tensor:
    d, h, w = shape
    return ((b * d + zyx[..., 0]) * h + zyx[..., 1]) * w + zyx[..., 2]


class SiteIndex:
    """Finds site rows by linear key: a dense table or the sorted keys (module doc).

    Args:
        keys: (N,) int64 unique linear keys of the sites, in row order.
        cells: the number of possible keys (an int), or None when it is not known
            statically (a symbolic batch size, e.g. the RoIs of stage II): sorted search.
    """

    def __init__(self, keys: Tensor, cells: int | None):
        self.n = keys.shape[0]
        self.cells = cells if isinstance(cells, int) and cells <= DENSE_CELLS else None
        if self.cells is not None:
            table = torch.full((self.cells + 1,), self.n, dtype=torch.int32, device=keys.device)
            self.table = table.index_put((keys,), torch.arange(self.n, dtype=torch.int32,
                                                               device=keys.device))
        else:
            self.sorted_keys, self.order = torch.sort(keys)

    def find(self, query: Tensor) -> Tensor:
        """Rows (int64, ``query``'s shape) of the sites with keys ``query``; N where none
        has it (a negative query matches nothing)."""
        if self.cells is None:
            return lookup(self.sorted_keys, self.order, query)
        q = torch.where(query >= 0, query, torch.full_like(query, self.cells))
        return self.table.index_select(0, q.reshape(-1)).view(query.shape).long()


def _cells(batch_size, shape: tuple[int, int, int]) -> int | None:
    return batch_size * shape[0] * shape[1] * shape[2] if isinstance(batch_size, int) else None


def _offsets(kernel_size: tuple[int, int, int], device) -> Tensor:
    """(K, 3) ``(iz, iy, ix)`` of every offset, in weight order."""
    kz, ky, kx = kernel_size
    grid = torch.meshgrid(torch.arange(kz, device=device), torch.arange(ky, device=device),
                          torch.arange(kx, device=device), indexing="ij")
    return torch.stack(grid, -1).reshape(-1, 3)


def _query(b: Tensor, zyx: Tensor, shape: tuple[int, int, int]) -> Tensor:
    """Keys of (..., 3) coordinates, -1 where outside the grid."""
    lim = torch.tensor(shape, device=zyx.device)
    inside = ((zyx >= 0) & (zyx < lim)).all(-1)
    return torch.where(inside, _linear(b, zyx, shape), torch.full_like(b, -1))


@dataclass
class GatherSubM:
    """Cached table of a submanifold convolution (``indice_dict`` entry of this engine)."""

    indices: Tensor
    kernel_size: tuple[int, int, int]
    table: Tensor


@dataclass
class GatherConv:
    """Cached sites of a strided convolution / pooling, for its ``SparseInverseConv3d``."""

    in_indices: Tensor
    in_shape: tuple[int, int, int]
    out_indices: Tensor
    out_shape: tuple[int, int, int]
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    table: Tensor
    out_index: SiteIndex


def _site_index(indices: Tensor, shape: tuple[int, int, int], batch_size) -> SiteIndex:
    idx = indices.long()
    return SiteIndex(_linear(idx[:, 0], idx[:, 1:], shape), _cells(batch_size, shape))


def subm_table(indices: Tensor, shape: tuple[int, int, int],
               kernel_size: tuple[int, int, int], batch_size=None) -> Tensor:
    """(N, K) table of a submanifold convolution: input ``c + (iz, iy, ix) - kernel // 2``."""
    index = _site_index(indices, shape, batch_size)
    idx = indices.long()
    half = torch.tensor([k // 2 for k in kernel_size], device=idx.device)
    coords = idx[:, None, 1:] + (_offsets(kernel_size, idx.device) - half)[None]  # (N, K, 3)
    b = idx[:, None, 0].expand(-1, coords.shape[1])
    return index.find(_query(b, coords, shape))


def strided_sites(indices: Tensor, shape: tuple[int, int, int], kernel_size, stride, padding,
                  out_shape: tuple[int, int, int], batch_size=None
                  ) -> tuple[Tensor, Tensor, SiteIndex]:
    """Output sites (M, 4) (sorted by ``(b, z, y, x)``, dtype of ``indices``), the (M, K)
    table (input ``o * stride - padding + (iz, iy, ix)``) and the :class:`SiteIndex` of the
    output sites, of a strided convolution (``batch_size`` None: not known statically)."""
    idx = indices.long()
    dev = idx.device
    offs = _offsets(kernel_size, dev)  # (K, 3)
    st = torch.tensor(stride, device=dev)
    pad = torch.tensor(padding, device=dev)
    t = idx[:, None, 1:] + pad - offs[None]  # (N, K, 3): o * stride
    o = torch.div(t, st, rounding_mode="floor")
    ok = ((t - o * st) == 0).all(-1)
    b = idx[:, None, 0].expand(-1, offs.shape[0])
    q = _query(b, o, out_shape)
    q = torch.where(ok, q, torch.full_like(q, -1)).reshape(-1)
    out_keys = _sorted_unique(q)
    out_keys = out_keys[out_keys >= 0]  # (M,) without the -1 of invalid targets
    d, h, w = out_shape
    ob = torch.div(out_keys, d * h * w, rounding_mode="floor")
    rem = out_keys - ob * (d * h * w)
    oz = torch.div(rem, h * w, rounding_mode="floor")
    rem = rem - oz * (h * w)
    oy = torch.div(rem, w, rounding_mode="floor")
    out_zyx = torch.stack([oz, oy, rem - oy * w], 1)  # (M, 3)
    out_indices = torch.cat([ob[:, None], out_zyx], 1).to(indices.dtype)
    index = _site_index(indices, shape, batch_size)
    src = out_zyx[:, None, :] * st - pad + offs[None]  # (M, K, 3)
    table = index.find(_query(ob[:, None].expand(-1, offs.shape[0]), src, shape))
    return out_indices, table, SiteIndex(out_keys, _cells(batch_size, out_shape))


def _sorted_unique(x: Tensor) -> Tensor:
    """``torch.unique(x)`` (sorted) by a sort and a first-of-run mask: OpenVINO's ONNX
    ``Unique`` leaves a shape its next node cannot read on small inputs."""
    s = torch.sort(x).values
    return s[s != torch.cat([s[:1] - 1, s[:-1]])]


def inverse_table(entry: GatherConv) -> Tensor:
    """(N, K) table of the inverse of ``entry``'s convolution, back on its N input sites:
    output ``c`` reads the coarse site ``(c + padding - (iz, iy, ix)) / stride``."""
    idx = entry.in_indices.long()
    dev = idx.device
    offs = _offsets(entry.kernel_size, dev)
    st = torch.tensor(entry.stride, device=dev)
    t = idx[:, None, 1:] + torch.tensor(entry.padding, device=dev) - offs[None]
    o = torch.div(t, st, rounding_mode="floor")
    ok = ((t - o * st) == 0).all(-1)
    b = idx[:, None, 0].expand(-1, offs.shape[0])
    q = _query(b, o, entry.out_shape)
    q = torch.where(ok, q, torch.full_like(q, -1))
    return entry.out_index.find(q)


def table_conv(features: Tensor, weight: Tensor, bias: Tensor | None, table: Tensor) -> Tensor:
    """(M, Cout) = sum over offsets ``k`` of ``features[table[:, k]] @ weight[:, k].T`` (+ bias).

    Args:
        features: (N, Cin). weight: (Cout, kz, ky, kx, Cin). table: (M, K) rows in [0, N].
    """
    n, cin = features.shape
    m, k = table.shape
    cout = weight.shape[0]
    ext = torch.cat([features, features.new_zeros(1, cin)])
    g = ext.index_select(0, table.reshape(-1)).reshape(m, k * cin)
    w = weight.to(features.dtype).reshape(cout, k, cin).permute(1, 2, 0).reshape(k * cin, cout)
    out = g @ w
    return out if bias is None else out + bias.to(out.dtype)


def table_max_pool(features: Tensor, table: Tensor) -> Tensor:
    """(M, C) max over the active inputs of each output's window (every output has one)."""
    n, c = features.shape
    m, k = table.shape
    ext = torch.cat([features, features.new_full((1, c), float("-inf"))])
    return ext.index_select(0, table.reshape(-1)).reshape(m, k, c).amax(1)
