"""Run parta2.sparse modules through spconv 2.x with the modules' own parameters.

Each module gets a lazily built spconv twin (kept out of ``state_dict``) whose
``weight`` / ``bias`` *are* the module's parameters, so gradients land on the
parta2 module. spconv's rulebooks are kept in ``indice_dict["__spconv__"]`` of the
parta2 ``SparseTensor`` chain (the newest, since spconv copies the dict at every layer), so
``indice_key`` sharing works as in spconv.
Used only for CUDA tensors (see :mod:`parta2.sparse.backend`). The bridge sits below
:mod:`parta2.sparse.modules`: it knows a module by its ``_subm`` / ``_inverse`` flags and its
spconv constructor attributes, never by its class, so the modules can import it.
"""

from __future__ import annotations

from .tensor import SparseTensor

__all__ = ["SPCONV_DICT_KEY", "to_spconv", "from_spconv", "spconv_forward"]

# Where spconv's own rulebooks live inside SparseTensor.indice_dict (spconv backend).
SPCONV_DICT_KEY = "__spconv__"


def to_spconv(x: SparseTensor):
    """A ``spconv.pytorch.SparseConvTensor`` view of ``x`` (int32 indices)."""
    import spconv.pytorch as spc

    shared = x.indice_dict.setdefault(SPCONV_DICT_KEY, {})
    return spc.SparseConvTensor(x.features, x.indices.int(), list(x.spatial_shape),
                                x.batch_size, indice_dict=shared)


def from_spconv(t, indice_dict: dict | None = None) -> SparseTensor:
    """A parta2 ``SparseTensor`` of a spconv tensor (``indice_dict``: the chain to join)."""
    return SparseTensor(t.features, t.indices, t.spatial_shape, t.batch_size, indice_dict)


def _make_twin(module):
    import spconv.pytorch as spc

    bias = module.bias is not None
    if module._subm:
        twin = spc.SubMConv3d(module.in_channels, module.out_channels, module.kernel_size,
                              bias=bias, indice_key=module.indice_key)
    elif module._inverse:
        twin = spc.SparseInverseConv3d(module.in_channels, module.out_channels,
                                       module.kernel_size, indice_key=module.indice_key,
                                       bias=bias)
    else:
        twin = spc.SparseConv3d(module.in_channels, module.out_channels, module.kernel_size,
                                stride=module.stride, padding=module.padding, bias=bias,
                                indice_key=module.indice_key)
    if tuple(twin.weight.shape) != tuple(module.weight.shape):
        raise RuntimeError(f"spconv weight layout {tuple(twin.weight.shape)} differs from "
                           f"parta2's {tuple(module.weight.shape)}")
    return twin


def _twin(module):
    twin = module.__dict__.get("_spconv_twin")
    if twin is None:
        twin = _make_twin(module)
        module.__dict__["_spconv_twin"] = twin
    twin.weight = module.weight
    if module.bias is not None:
        twin.bias = module.bias
    twin.train(module.training)
    return twin


def spconv_forward(module, x: SparseTensor) -> SparseTensor:
    """``module(x)`` computed by spconv."""
    out = _twin(module)(to_spconv(x))
    # spconv gives every output a *copy* of the input's indice_dict plus its own entry; keep the
    # newest (a superset) as the chain's spconv dict.
    x.indice_dict[SPCONV_DICT_KEY] = out.indice_dict
    if module._subm:
        return x.replace_feature(out.features)
    indices = out.indices.to(x.indices.dtype) if out.indices.dtype != x.indices.dtype \
        else out.indices
    return SparseTensor(out.features, indices, out.spatial_shape, out.batch_size, x.indice_dict)


def spconv_version() -> str | None:
    """Installed spconv version, or ``None``."""
    try:
        import spconv
    except Exception:  # pragma: no cover - environment dependent
        return None
    return getattr(spconv, "__version__", "unknown")

