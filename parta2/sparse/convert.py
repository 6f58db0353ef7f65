"""Load spconv / OpenPCDet sparse-convolution weights into parta2.sparse modules.

parta2 stores a sparse convolution weight as ``(Cout, kz, ky, kx, Cin)`` (spconv 2.x
implicit-GEMM layout). Checkpoints in the wild use one of:

====================  ========================  =========================================
``source_layout``     weight shape              written by
====================  ========================  =========================================
``"spconv2"``         (Cout, kz, ky, kx, Cin)   spconv 2.x (default algorithms); kept
``"spconv1"``         (kz, ky, kx, Cin, Cout)   spconv 1.x -- OpenPCDet's released models
``"spconv2_native"``  (kz, ky, kx, Cout, Cin)   spconv 2.x with ``algo=ConvAlgo.Native``
====================  ========================  =========================================

``"auto"`` (needs ``model``) keeps a weight whose shape already matches the model's
and otherwise tries ``spconv1`` then ``spconv2_native`` -- the order of OpenPCDet's
own loader. When ``Cin == Cout`` those two have the same shape, so ``auto`` reads
such a weight as spconv 1.x; pass ``source_layout`` explicitly if that is wrong.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping

import torch
from torch import nn

from ..errors import CheckpointError
from .modules import SparseConv3d, SparseInverseConv3d, SubMConv3d

__all__ = ["convert_spconv_state_dict", "SOURCE_LAYOUTS"]

# permutation from each source layout to (Cout, kz, ky, kx, Cin)
_PERMUTATIONS = {
    "spconv2": (0, 1, 2, 3, 4),
    "spconv1": (4, 0, 1, 2, 3),
    "spconv2_native": (3, 0, 1, 2, 4),
}
SOURCE_LAYOUTS = ("auto", *_PERMUTATIONS)


def _sparse_weight_shapes(model: nn.Module) -> dict[str, torch.Size]:
    kinds = (SubMConv3d, SparseConv3d, SparseInverseConv3d)
    return {
        (f"{name}." if name else "") + "weight": module.weight.shape
        for name, module in model.named_modules()
        if isinstance(module, kinds)
    }


def convert_spconv_state_dict(
    state_dict: Mapping[str, torch.Tensor],
    model: nn.Module | None = None,
    source_layout: str = "auto",
) -> OrderedDict:
    """Return a copy of ``state_dict`` with sparse-conv weights in parta2's layout.

    Args:
        state_dict: spconv / OpenPCDet parameters (key names as the parta2 model's, e.g.
            ``conv_input.0.weight`` for a ``SparseSequential`` like OpenPCDet's).
        model: the parta2 model to load into; its ``SubMConv3d`` / ``SparseConv3d`` /
            ``SparseInverseConv3d`` weights say which keys to convert and to what shape.
            Without it, every 5-D tensor whose key ends in ``weight`` is converted (so dense
            ``Conv3d`` weights must not be in ``state_dict``) and ``source_layout`` must be
            given.
        source_layout: one of ``SOURCE_LAYOUTS`` (table in the module docstring).

    Raises:
        CheckpointError: a sparse weight fits no layout, or fits only another shape.
    """
    if source_layout not in SOURCE_LAYOUTS:
        raise ValueError(f"source_layout must be one of {SOURCE_LAYOUTS}, got {source_layout!r}")
    if model is None and source_layout == "auto":
        raise ValueError("source_layout='auto' needs the model to compare shapes with")
    targets = _sparse_weight_shapes(model) if model is not None else None
    out: OrderedDict = OrderedDict()
    for key, value in state_dict.items():
        if targets is not None:
            convert = key in targets and value.dim() == 5
        else:
            convert = key.endswith("weight") and value.dim() == 5
        if not convert:
            out[key] = value
            continue
        target = targets[key] if targets is not None else None
        if source_layout != "auto":
            new = value.permute(*_PERMUTATIONS[source_layout]).contiguous()
            if target is not None and new.shape != target:
                raise CheckpointError(
                    f"{key}: {source_layout} weight {tuple(value.shape)} becomes "
                    f"{tuple(new.shape)}, the model needs {tuple(target)}")
            out[key] = new
            continue
        if value.shape == target:
            out[key] = value
            continue
        for layout in ("spconv1", "spconv2_native"):
            new = value.permute(*_PERMUTATIONS[layout])
            if new.shape == target:
                out[key] = new.contiguous()
                break
        else:
            raise CheckpointError(
                f"{key}: weight {tuple(value.shape)} fits no spconv layout for the model's "
                f"{tuple(target)} (Cout, kz, ky, kx, Cin)")
    return out
