"""Backend switch: parta2's torch engine (default, any device), spconv (CUDA only), or the
graph-friendly gather engine (any device; what ``parta2.export`` captures).

``"torch"``: :mod:`parta2.sparse.functional`, on every device, deterministic on the CPU.
``"gather"``: :mod:`parta2.sparse.gather`, neighbour tables and one GEMM per convolution,
inference-oriented, exportable (``torch.export`` / ONNX).
``"spconv"``: spconv 2.x (``pip install spconv-cu12x``) for tensors on CUDA; tensors on
the CPU still use the torch engine, because spconv's CPU build cannot run backward
(it asks for a CUDA stream) and its CPU scatter races when torch uses > 1 thread.

Selection, most specific first: a module's ``backend`` attribute (``None`` = follow
the global), then :func:`set_backend` / the :func:`use_backend` context manager.
Both backends read the same ``weight`` (Cout, kz, ky, kx, Cin) and ``bias``
parameters, so a checkpoint moves between them unchanged.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch

__all__ = ["BACKENDS", "GEMM_PRECISIONS", "set_backend", "get_backend", "use_backend",
           "spconv_available", "set_gemm_precision"]

BACKENDS = ("torch", "spconv", "gather")
_state = {"backend": "torch"}
# Tests only: let the spconv backend run on CPU tensors (forward, 1 thread) to check that
# both backends agree where no GPU is available.
allow_spconv_cpu = False


def set_backend(name: str) -> None:
    """Select the global backend: ``"torch"`` or ``"spconv"``."""
    if name not in BACKENDS:
        raise ValueError(f"unknown sparse backend {name!r}; choose one of {BACKENDS}")
    _state["backend"] = name


def get_backend() -> str:
    """The global backend name."""
    return _state["backend"]


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """``with use_backend("spconv"): ...`` -- the global backend inside the block."""
    previous = get_backend()
    set_backend(name)
    try:
        yield
    finally:
        set_backend(previous)


@functools.cache
def spconv_available() -> bool:
    """True when ``spconv.pytorch`` imports."""
    try:
        import spconv.pytorch  # noqa: F401
    except Exception:  # pragma: no cover - depends on the environment
        return False
    return True


def resolve(module_backend: str | None, features: torch.Tensor) -> str:
    """The backend that runs a module on ``features``: ``"spconv"`` only when requested,
    importable, and the features are on CUDA (or ``allow_spconv_cpu``)."""
    name = module_backend if module_backend is not None else get_backend()
    if name not in BACKENDS:
        raise ValueError(f"unknown sparse backend {name!r}; choose one of {BACKENDS}")
    if name == "spconv" and (features.is_cuda or allow_spconv_cpu) and spconv_available():
        return "spconv"
    return "gather" if name == "gather" else "torch"


#: GEMM precisions of the torch engine's convolutions (``parta2.sparse.functional``):
#: ``"float32"``; ``"bfloat16"`` (bf16 operands, float32 sums); ``"auto"``: bfloat16 for
#: features on a CPU with native bf16 dot products (:func:`parta2.machine.has_native_bf16`,
#: read once), float32 otherwise (CUDA included).
GEMM_PRECISIONS = ("float32", "bfloat16", "auto")


@functools.cache
def _native_bf16() -> bool:
    from parta2.machine import has_native_bf16

    return has_native_bf16()


def gemm_dtype(precision: str, features: torch.Tensor) -> torch.dtype | None:
    """The ``gemm_dtype`` of :func:`parta2.sparse.functional.sparse_conv` for a module's
    ``gemm_precision`` and its input features (``None``: the compute dtype)."""
    if precision == "float32":
        return None
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto":
        return torch.bfloat16 if features.device.type == "cpu" and _native_bf16() else None
    raise ValueError(f"unknown gemm precision {precision!r}; choose one of {GEMM_PRECISIONS}")


def set_gemm_precision(module: torch.nn.Module, precision: str) -> int:
    """Set ``gemm_precision`` on every sparse convolution in ``module``; returns how many."""
    if precision not in GEMM_PRECISIONS:
        raise ValueError(f"unknown gemm precision {precision!r}; choose one of {GEMM_PRECISIONS}")
    n = 0
    for m in module.modules():
        if hasattr(m, "gemm_precision"):
            m.gemm_precision = precision
            n += 1
    return n
