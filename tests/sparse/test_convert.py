"""convert_spconv_state_dict: spconv 1.x / 2.x weight layouts -> (Cout, kz, ky, kx, Cin)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from parta2.errors import CheckpointError
from parta2.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseSequential,
    SubMConv3d,
    convert_spconv_state_dict,
)


def _model():
    torch.manual_seed(0)
    return nn.ModuleDict({
        "conv_input": SparseSequential(SubMConv3d(4, 16, 3, indice_key="subm1"),
                                       nn.BatchNorm1d(16)),
        "down": SparseSequential(SparseConv3d(16, 32, (3, 1, 1), (2, 1, 1), bias=True)),
        "same": SubMConv3d(8, 8, 3),
        "inv": SparseInverseConv3d(32, 16, (2, 3, 1), indice_key="x"),
        "dense3d": nn.Conv3d(2, 3, 3),
    })


def _as_layout(state, layout):
    """Our state dict rewritten the way spconv of ``layout`` stores it."""
    inverse = {"spconv1": (1, 2, 3, 4, 0), "spconv2_native": (1, 2, 3, 0, 4)}[layout]
    out = {}
    for k, v in state.items():
        sparse = k.endswith("weight") and v.dim() == 5 and not k.startswith("dense3d")
        out[k] = v.permute(*inverse).contiguous() if sparse else v
    return out


@pytest.mark.parametrize("layout", ["spconv1", "spconv2_native"])
def test_explicit_layouts_round_trip(layout):
    model = _model()
    state = model.state_dict()
    foreign = _as_layout(state, layout)
    converted = convert_spconv_state_dict(foreign, model, source_layout=layout)
    model.load_state_dict(converted)
    for k, v in state.items():
        assert torch.equal(converted[k], v), k


def test_auto_prefers_spconv1_like_openpcdet():
    model = _model()
    state = model.state_dict()
    converted = convert_spconv_state_dict(_as_layout(state, "spconv1"), model)
    for k, v in state.items():
        assert torch.equal(converted[k], v), k
    # already in parta2 / spconv 2.x layout: unchanged
    same = convert_spconv_state_dict(state, model)
    for k, v in state.items():
        assert torch.equal(same[k], v)
    # Cin != Cout: the native 2.x layout is recognised by shape
    native = _as_layout(state, "spconv2_native")
    auto = convert_spconv_state_dict(native, model)
    assert torch.equal(auto["conv_input.0.weight"], state["conv_input.0.weight"])


def test_without_model_and_errors():
    model = _model()
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("dense3d")}
    converted = convert_spconv_state_dict(_as_layout(state, "spconv1"), source_layout="spconv1")
    assert torch.equal(converted["down.0.weight"], state["down.0.weight"])
    with pytest.raises(ValueError, match="needs the model"):
        convert_spconv_state_dict(state)
    with pytest.raises(ValueError, match="source_layout"):
        convert_spconv_state_dict(state, model, source_layout="nope")
    bad = dict(model.state_dict(), **{"same.weight": torch.zeros(8, 3, 3, 2, 8)})
    with pytest.raises(CheckpointError):
        convert_spconv_state_dict(bad, model)
    with pytest.raises(CheckpointError):
        convert_spconv_state_dict(_as_layout(state, "spconv1"), model, source_layout="spconv2")
