"""parta2.sparse: sparse 3D convolutions in plain PyTorch, spconv-compatible.

    from parta2.sparse import SparseTensor, SubMConv3d, SparseConv3d, \
        SparseInverseConv3d, SparseMaxPool3d, SparseSequential

* :class:`SparseTensor` -- features (N, C) on sites (N, 4) ``[b, z, y, x]`` of a
  ``(D, H, W)`` grid; ``.dense()``, ``.replace_feature()``, rulebook cache ``indice_dict``.
* Modules with spconv's constructor arguments; weight ``(Cout, kz, ky, kx, Cin)``
  (spconv 2.x layout; see :mod:`parta2.sparse.modules`), :func:`convert_spconv_state_dict`
  for spconv 1.x / OpenPCDet checkpoints.
* Backends (:mod:`parta2.sparse.backend`): ``"torch"`` (default; CPU and CUDA,
  deterministic on CPU) and ``"spconv"`` (CUDA tensors, when spconv is installed):
  :func:`set_backend`, :func:`use_backend`, or a module's ``backend`` attribute.
* GEMM precision of the torch engine: a module's ``gemm_precision`` (``"float32"``, the
  default; ``"bfloat16"``; ``"auto"``: bf16 on CPUs with native bf16 dot products),
  :func:`set_gemm_precision` for every convolution of a model.
* :class:`SparseFlattenLinear` -- ``nn.Linear`` on ``x.dense()`` flattened, computed on the
  sites (one small GEMM per occupied cell; stage II's first FC).
"""

from .backend import get_backend, set_backend, set_gemm_precision, spconv_available, use_backend
from .convert import convert_spconv_state_dict
from .flatten_linear import (
    SparseFlattenLinear,
    sparse_flatten_linear,
    upgrade_model_state,
    upgrade_optimizer_state,
    weight_from_dense,
    weight_to_dense,
)
from .modules import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseModule,
    SparseSequential,
    SubMConv3d,
)
from .tensor import SparseTensor

__all__ = [
    "SparseTensor",
    "SparseModule",
    "SubMConv3d",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseMaxPool3d",
    "SparseSequential",
    "SparseFlattenLinear",
    "sparse_flatten_linear",
    "weight_from_dense",
    "weight_to_dense",
    "upgrade_model_state",
    "upgrade_optimizer_state",
    "convert_spconv_state_dict",
    "set_backend",
    "get_backend",
    "use_backend",
    "spconv_available",
    "set_gemm_precision",
]
