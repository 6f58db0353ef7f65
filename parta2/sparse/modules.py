"""spconv-compatible sparse 3D convolution modules.

Weight layout (the same as spconv 2.x's default implicit-GEMM algorithms):
``weight`` is ``(Cout, kz, ky, kx, Cin)``, ``bias`` is ``(Cout,)``. Output site
``o`` of a convolution receives ``features[i] @ weight[:, iz, iy, ix, :].T`` from
input site ``i = o * stride - padding + (iz, iy, ix)`` -- the cross-correlation of
``torch.nn.functional.conv3d`` with ``conv3d_weight = weight.permute(0, 4, 1, 2, 3)``
(``SubMConv3d`` uses padding ``kernel // 2`` and keeps only the input sites).
``SparseInverseConv3d`` is ``conv_transpose3d`` with
``weight.permute(4, 0, 1, 2, 3)``, read at the input sites of its paired
``SparseConv3d``. Checkpoints of spconv 1.x / OpenPCDet ``(kz, ky, kx, Cin, Cout)``
load through :func:`parta2.sparse.convert_spconv_state_dict`.

Constructor arguments are spconv's, except that ``bias`` defaults to ``False``
(spconv: ``True``; OpenPCDet always passes ``False``). ``dilation`` is accepted and
must be 1. ``SubMConv3d`` accepts and ignores ``padding`` (as spconv does).

Caching: with an ``indice_key``, a ``SubMConv3d`` stores its rulebook in the input's
``indice_dict`` and every later ``SubMConv3d`` with that key on the same sites reuses
it; a ``SparseConv3d`` / ``SparseMaxPool3d`` stores its pairs for the
``SparseInverseConv3d`` with the same key, which restores exactly the input sites
(set and order) of that convolution.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import torch
from torch import nn

from parta2.capture import capturing

from . import backend as _backend
from . import gather as _gather
from .functional import sparse_conv, sparse_max_pool
from .rulebook import Rulebook, conv_rulebook, subm_rulebook, triple
from .spconv_bridge import spconv_forward
from .tensor import SparseTensor

__all__ = [
    "SparseModule", "SubMConv3d", "SparseConv3d", "SparseInverseConv3d", "SparseMaxPool3d",
    "SparseSequential",
]


@dataclass
class SubMEntry:
    """Cached rulebook of a submanifold convolution."""

    rulebook: Rulebook
    indices: torch.Tensor
    kernel_size: tuple[int, int, int]


@dataclass
class ConvEntry:
    """Cached pairs of a strided convolution / pooling (found by SparseInverseConv3d)."""

    rulebook: Rulebook
    in_indices: torch.Tensor
    in_spatial_shape: tuple[int, int, int]
    out_indices: torch.Tensor
    out_spatial_shape: tuple[int, int, int]
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    in_site_tables: dict = field(default_factory=dict, repr=False)
    _inverse: Rulebook | None = field(default=None, repr=False)

    @property
    def inverse(self) -> Rulebook:
        if self._inverse is None:
            self._inverse = self.rulebook.transposed()
        return self._inverse


def _same_sites(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a is b or (a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b))


def _check_dilation(dilation) -> None:
    if triple(dilation, "dilation") != (1, 1, 1):
        raise NotImplementedError(f"dilation {dilation!r}: only dilation 1 is supported")


class SparseModule(nn.Module):
    """Base class of modules that take and return a :class:`SparseTensor`.

    ``SparseSequential`` hands these the whole tensor and every other module only
    ``.features``."""


class _SparseConvBase(SparseModule):
    _subm = False
    _inverse = False

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, padding=0, dilation=1,
                 bias=False, indice_key=None):
        super().__init__()
        _check_dilation(dilation)
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = triple(kernel_size, "kernel_size")
        self.stride = triple(stride, "stride")
        self.padding = triple(padding, "padding")
        self.dilation = (1, 1, 1)
        self.indice_key = indice_key
        self.backend: str | None = None  # None: the global backend (parta2.sparse.set_backend)
        #: GEMM precision of the torch engine: "float32", "bfloat16" or "auto" (bf16 on a
        #: CPU with native bf16 dot products, else float32); parta2.sparse.set_gemm_precision
        self.gemm_precision: str = "float32"
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.kernel_size,
                                               self.in_channels))
        if bias:
            self.bias = nn.Parameter(torch.empty(self.out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """spconv's initialisation: Kaiming-uniform(a=sqrt(5)) on fan_in = K * Cin."""
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            bound = 1.0 / math.sqrt(self.weight[0].numel())
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        s = (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
             f"stride={self.stride}, padding={self.padding}, bias={self.bias is not None}")
        if self.indice_key is not None:
            s += f", indice_key={self.indice_key!r}"
        return s

    def _check_input(self, x: SparseTensor) -> None:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} channels, "
                             f"got {x.features.shape[1]}")

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        engine = _backend.resolve(self.backend, x.features)
        if engine == "spconv":
            return spconv_forward(self, x)
        if engine == "gather":
            return self._gather_forward(x)
        return self._torch_forward(x)

    def _gemm_dtype(self, x: SparseTensor) -> torch.dtype | None:
        return _backend.gemm_dtype(self.gemm_precision, x.features)

    def _torch_forward(self, x: SparseTensor) -> SparseTensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _gather_forward(self, x: SparseTensor) -> SparseTensor:  # pragma: no cover - abstract
        raise NotImplementedError


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse convolution: output sites = input sites (spconv's SubMConv3d)."""

    _subm = True

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, padding=0, dilation=1,
                 bias=False, indice_key=None):
        if triple(stride, "stride") != (1, 1, 1):
            raise ValueError("SubMConv3d has stride 1")
        super().__init__(in_channels, out_channels, kernel_size, 1, padding, dilation, bias,
                         indice_key)

    def _rulebook(self, x: SparseTensor) -> Rulebook:
        key = self.indice_key
        entry = x.indice_dict.get(key) if key is not None else None
        if entry is not None:
            if not isinstance(entry, SubMEntry):
                raise ValueError(f"indice_key {key!r} belongs to a {type(entry).__name__}, "
                                 "not a submanifold convolution")
            if entry.kernel_size == self.kernel_size and _same_sites(entry.indices, x.indices):
                return entry.rulebook
            if entry.kernel_size != self.kernel_size:
                raise ValueError(f"indice_key {key!r} was built for kernel {entry.kernel_size}, "
                                 f"this SubMConv3d has {self.kernel_size}")
            raise ValueError(f"indice_key {key!r} was built for other sites; use a new key")
        rb = subm_rulebook(x, self.kernel_size)
        if key is not None:
            x.indice_dict[key] = SubMEntry(rb, x.indices, self.kernel_size)
        return rb

    def _torch_forward(self, x: SparseTensor) -> SparseTensor:
        rb = self._rulebook(x)
        feats = sparse_conv(x.features, self.weight, self.bias, rb, self._gemm_dtype(x))
        return x.replace_feature(feats)

    def _gather_forward(self, x: SparseTensor) -> SparseTensor:
        key = None if self.indice_key is None else ("gather", self.indice_key)
        entry = x.indice_dict.get(key) if key is not None else None
        # the same index tensor only: comparing values would be a data-dependent branch
        if not (isinstance(entry, _gather.GatherSubM) and entry.indices is x.indices
                and entry.kernel_size == self.kernel_size):
            entry = _gather.GatherSubM(x.indices, self.kernel_size, _gather.subm_table(
                x.indices, x.spatial_shape, self.kernel_size, x.batch_size))
            if key is not None:
                x.indice_dict[key] = entry
        return x.replace_feature(_gather.table_conv(x.features, self.weight, self.bias,
                                                    entry.table))


def _strided_entry(module, x: SparseTensor) -> ConvEntry:
    key = module.indice_key
    entry = x.indice_dict.get(key) if key is not None else None
    if (isinstance(entry, ConvEntry) and entry.kernel_size == module.kernel_size
            and entry.stride == module.stride and entry.padding == module.padding
            and entry.in_spatial_shape == x.spatial_shape
            and _same_sites(entry.in_indices, x.indices)):
        return entry
    if entry is not None and not isinstance(entry, ConvEntry):
        raise ValueError(f"indice_key {key!r} belongs to a {type(entry).__name__}")
    rb, out_indices, out_shape = conv_rulebook(x, module.kernel_size, module.stride,
                                               module.padding)
    entry = ConvEntry(rb, x.indices, x.spatial_shape, out_indices, out_shape, module.kernel_size,
                      module.stride, module.padding, x._site_tables)
    if key is not None:
        x.indice_dict[key] = entry
    return entry


def _gather_entry(module, x: SparseTensor) -> _gather.GatherConv:
    from .rulebook import conv_output_shape

    out_shape = conv_output_shape(x.spatial_shape, module.kernel_size, module.stride,
                                  module.padding)
    out_indices, table, out_index = _gather.strided_sites(
        x.indices, x.spatial_shape, module.kernel_size, module.stride, module.padding, out_shape,
        x.batch_size)
    entry = _gather.GatherConv(x.indices, x.spatial_shape, out_indices, out_shape,
                               module.kernel_size, module.stride, module.padding, table,
                               out_index)
    if module.indice_key is not None:
        x.indice_dict[("gather", module.indice_key)] = entry
    return entry


class SparseConv3d(_SparseConvBase):
    """Strided sparse convolution: output sites = the dense receptive field of the inputs."""

    def _torch_forward(self, x: SparseTensor) -> SparseTensor:
        entry = _strided_entry(self, x)
        feats = sparse_conv(x.features, self.weight, self.bias, entry.rulebook,
                            self._gemm_dtype(x))
        return SparseTensor(feats, entry.out_indices, entry.out_spatial_shape, x.batch_size,
                            x.indice_dict)

    def _gather_forward(self, x: SparseTensor) -> SparseTensor:
        entry = _gather_entry(self, x)
        feats = _gather.table_conv(x.features, self.weight, self.bias, entry.table)
        return SparseTensor(feats, entry.out_indices, entry.out_shape, x.batch_size,
                            x.indice_dict)


class SparseInverseConv3d(_SparseConvBase):
    """Inverse of the ``SparseConv3d`` with the same ``indice_key``: back to its input sites.

    Args (spconv order): in_channels, out_channels, kernel_size (must equal the paired
    convolution's), indice_key (required), bias=False.
    """

    _inverse = True

    def __init__(self, in_channels, out_channels, kernel_size, indice_key=None, bias=False):
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, 1, bias, indice_key)

    def _torch_forward(self, x: SparseTensor) -> SparseTensor:
        key = self.indice_key
        entry = x.indice_dict.get(key) if key is not None else None
        if not isinstance(entry, ConvEntry):
            raise ValueError(f"SparseInverseConv3d(indice_key={key!r}) needs the SparseConv3d "
                             "with that indice_key earlier in the same network")
        if entry.kernel_size != self.kernel_size:
            raise ValueError(f"kernel {self.kernel_size} differs from the paired "
                             f"convolution's {entry.kernel_size}")
        if x.spatial_shape != entry.out_spatial_shape or not _same_sites(x.indices,
                                                                          entry.out_indices):
            raise ValueError(f"SparseInverseConv3d(indice_key={key!r}): the input sites are not "
                             "the output sites of the paired SparseConv3d")
        feats = sparse_conv(x.features, self.weight, self.bias, entry.inverse,
                            self._gemm_dtype(x))
        out = SparseTensor(feats, entry.in_indices, entry.in_spatial_shape, x.batch_size,
                           x.indice_dict)
        out._site_tables = entry.in_site_tables
        return out

    def _gather_forward(self, x: SparseTensor) -> SparseTensor:
        key = self.indice_key
        entry = x.indice_dict.get(("gather", key)) if key is not None else None
        if not isinstance(entry, _gather.GatherConv):
            raise ValueError(f"SparseInverseConv3d(indice_key={key!r}) needs the SparseConv3d "
                             "with that indice_key earlier in the same network")
        if entry.kernel_size != self.kernel_size:
            raise ValueError(f"kernel {self.kernel_size} differs from the paired "
                             f"convolution's {entry.kernel_size}")
        if x.indices is not entry.out_indices and (
                capturing() or not _same_sites(x.indices, entry.out_indices)):
            raise ValueError(f"SparseInverseConv3d(indice_key={key!r}): the input sites are not "
                             "the output sites of the paired SparseConv3d")
        feats = _gather.table_conv(x.features, self.weight, self.bias,
                                   _gather.inverse_table(entry))
        return SparseTensor(feats, entry.in_indices, entry.in_shape, x.batch_size,
                            x.indice_dict)


class SparseMaxPool3d(SparseModule):
    """Max over the active inputs of each window; output sites as ``SparseConv3d``'s.

    Args (spconv's): kernel_size, stride=None (= kernel_size), padding=0, dilation=1,
    indice_key=None (stores the pairs for a ``SparseInverseConv3d``).

    Always runs on the torch engine: spconv's max pool starts from a zero buffer, i.e. returns
    ``max(0, max over active inputs)`` -- the same only for non-negative features."""

    def __init__(self, kernel_size, stride=None, padding=0, dilation=1, indice_key=None):
        super().__init__()
        _check_dilation(dilation)
        self.kernel_size = triple(kernel_size, "kernel_size")
        self.stride = self.kernel_size if stride is None else triple(stride, "stride")
        self.padding = triple(padding, "padding")
        self.dilation = (1, 1, 1)
        self.indice_key = indice_key

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}, stride={self.stride}, padding={self.padding}"

    def forward(self, x: SparseTensor) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"SparseMaxPool3d expects a SparseTensor, got {type(x).__name__}")
        if _backend.resolve(None, x.features) == "gather":
            g = _gather_entry(self, x)
            return SparseTensor(_gather.table_max_pool(x.features, g.table), g.out_indices,
                                g.out_shape, x.batch_size, x.indice_dict)
        entry = _strided_entry(self, x)
        feats = sparse_max_pool(x.features, entry.rulebook)
        return SparseTensor(feats, entry.out_indices, entry.out_spatial_shape, x.batch_size,
                            x.indice_dict)


class SparseSequential(SparseModule, nn.Sequential):
    """``nn.Sequential`` for sparse networks (spconv's SparseSequential).

    A :class:`SparseModule` receives the ``SparseTensor``; any other module (BatchNorm1d,
    ReLU, Linear, ...) is applied to ``.features`` and the sites are kept. Accepts modules
    positionally or one ``OrderedDict``, so state-dict keys match spconv's / OpenPCDet's."""

    def __init__(self, *args, **kwargs):
        if len(args) == 1 and isinstance(args[0], OrderedDict):
            nn.Sequential.__init__(self, args[0])
        else:
            nn.Sequential.__init__(self, *args)
        for name, module in kwargs.items():
            self.add_module(name, module)

    def forward(self, x):
        for module in self:
            if isinstance(module, SparseModule) or not isinstance(x, SparseTensor):
                x = module(x)
            elif capturing() or x.features.shape[0]:
                x = x.replace_feature(module(x.features))
        return x
