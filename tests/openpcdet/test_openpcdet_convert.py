"""OpenPCDet <-> parta2 state-dict conversion: complete, strict both ways, and the file / CLI /
Python API around it."""

from __future__ import annotations

import pickle
from collections import OrderedDict

import pytest
import torch
from opc_harness import CONFIGS, HERE, load_manifest, regenerate_weights

from parta2.cli import main
from parta2.engine.checkpoint import CheckpointError, save_weights
from parta2.engine.config import config_to_dict, load_config
from parta2.engine.inference import Detector
from parta2.engine.openpcdet import (
    export_openpcdet,
    model_from_openpcdet,
    preset_for,
    read_openpcdet_state,
)
from parta2.model.builder import build_model
from parta2.model.openpcdet import OpenPCDetKeyError, from_openpcdet, to_openpcdet
from parta2.sparse import weight_to_dense

VARIANTS = ["anchor", "free"]


def _template(variant: str, overrides: list[str] | None = None) -> dict[str, torch.Tensor]:
    cfg = load_config(CONFIGS[variant], overrides)
    return build_model(cfg.model, cfg.class_names).state_dict()


@pytest.fixture(scope="module")
def weights():
    return {v: regenerate_weights(load_manifest(v)) for v in VARIANTS}


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_openpcdet_key_has_a_parta2_weight(variant):
    """The preset's parta2 model, named the OpenPCDet way, has exactly the keys and shapes of
    OpenPCDet's ``model.state_dict()`` (the manifests list it, from OpenPCDet's own code)."""
    manifest = {e["key"]: tuple(e["shape"]) for e in load_manifest(variant)["entries"]}
    ours = {k: tuple(v.shape) for k, v in to_openpcdet(_template(variant)).items()}
    assert set(ours) == set(manifest), set(ours) ^ set(manifest)
    assert ours == manifest


@pytest.mark.parametrize("variant", VARIANTS)
def test_round_trip_is_exact(weights, variant):
    opc = weights[variant]
    sd = from_openpcdet(opc, _template(variant))
    back = to_openpcdet(sd)
    assert set(back) == set(opc)
    for k, v in opc.items():
        assert torch.equal(back[k], v), k


def test_first_shared_fc_columns_follow_the_concatenation(weights):
    """OpenPCDet's first FC reads [conv_rpn | conv_part] (64 channels x 12^3 cells each); parta2's
    [part | sem]: the part block of parta2's weight is OpenPCDet's second block."""
    opc = weights["anchor"]["roi_head.shared_fc_layer.0.weight"][..., 0]  # (256, 221184)
    stored = from_openpcdet(weights["anchor"], _template("anchor"))["roi_head.shared_fc.0.weight"]
    cells = 12 ** 3
    assert stored.shape == (cells, 128, 256)  # cell-major (parta2.sparse.SparseFlattenLinear)
    # input (channel c, cell k) of parta2 is OpenPCDet's column (64 + c) * cells + k for c < 64
    for k, c, o in ((0, 0, 0), (5, 3, 7), (cells - 1, 63, 255), (100, 64, 1), (cells - 1, 127, 9)):
        assert stored[k, c, o] == opc[o, ((c + 64) % 128) * cells + k]
    ours = weight_to_dense(stored)
    assert torch.equal(ours[:, : 64 * cells], opc[:, 64 * cells:])
    assert torch.equal(ours[:, 64 * cells:], opc[:, : 64 * cells])


def test_a_missing_key_is_named(weights):
    opc = dict(weights["anchor"])
    del opc["backbone_3d.conv_up_m2.1.running_var"]
    with pytest.raises(OpenPCDetKeyError, match=r"missing in the source: backbone\.up2\.merge\.bn\.running_var"):
        from_openpcdet(opc, _template("anchor"))


def test_an_unused_key_is_named(weights):
    opc = dict(weights["anchor"])
    opc["point_head.box_layers.0.weight"] = torch.zeros(128, 16)
    with pytest.raises(OpenPCDetKeyError, match=r"left unused: point_head\.box_layers\.0\.weight"):
        from_openpcdet(opc, _template("anchor"))


def test_a_shape_mismatch_is_named(weights):
    """A parta2 config of another architecture (3 input channels) does not take the weights."""
    with pytest.raises(OpenPCDetKeyError, match=r"shape mismatch: backbone_3d\.conv_input\.0\.weight"):
        from_openpcdet(weights["anchor"], _template("anchor", ["model.backbone.input_channels=3"]))


def test_a_first_fc_of_another_pooling_grid_is_named(weights):
    """OpenPCDet's 12^3 pooling read by a 14^3 config: its first FC's 221 184 columns are no
    whole number of 7^3 cells; the mismatch is listed, not a bare ValueError."""
    with pytest.raises(OpenPCDetKeyError, match=r"shape mismatch: roi_head\.shared_fc_layer\.0\.weight"):
        from_openpcdet(weights["anchor"], _template("anchor", ["model.roi_head.pool_size=[14,14,14]"]))


def test_the_free_weights_do_not_fit_the_anchor_preset(weights):
    with pytest.raises(OpenPCDetKeyError) as info:
        from_openpcdet(weights["free"], _template("anchor"))
    msg = str(info.value)
    assert "missing in the source" in msg and "in all)" in msg  # the RPN's ~100 keys, counted
    assert "left unused: point_head.cls_layers.1.weight" in msg and "(40 in all)" in msg
    assert "shape mismatch: point_head.cls_layers.0.weight (128, 16)" in msg


def test_to_openpcdet_refuses_a_parta2_only_layer():
    sd = _template("anchor")
    sd["roi_head.aggregation.merge.0.conv.weight"] = torch.zeros(1)
    with pytest.raises(OpenPCDetKeyError, match="roi_head.aggregation.merge.0.conv.weight"):
        to_openpcdet(sd)


# ------------------------------------------------------------------ files

def test_checkpoint_wrapper_and_bare_state_dict(tmp_path, weights):
    opc = OrderedDict(list(weights["anchor"].items())[:3])
    wrapped = tmp_path / "ckpt.pth"
    torch.save({"epoch": 80, "it": 1, "model_state": opc, "optimizer_state": {"state": {}},
                "version": "pcdet+0.6.0"}, wrapped)
    state, info = read_openpcdet_state(wrapped)
    assert list(state) == list(opc) and info == {"epoch": 80, "it": 1, "version": "pcdet+0.6.0"}
    bare = tmp_path / "bare.pth"
    torch.save(opc, bare)
    assert list(read_openpcdet_state(bare)[0]) == list(opc)


class _NotData:
    pass


def test_files_that_are_not_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        read_openpcdet_state(tmp_path / "absent.pth")
    code = tmp_path / "code.pth"
    with open(code, "wb") as f:
        pickle.dump({"model_state": _NotData()}, f, protocol=2)
    with pytest.raises(CheckpointError, match="weights_only"):
        read_openpcdet_state(code)
    lst = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], lst)
    with pytest.raises(CheckpointError, match="not a checkpoint dict"):
        read_openpcdet_state(lst)
    empty = tmp_path / "empty.pth"
    torch.save({"model_state": {}}, empty)
    with pytest.raises(CheckpointError, match="no model_state"):
        read_openpcdet_state(empty)


def test_preset_from_keys(weights):
    assert preset_for(weights["anchor"]) == "PartA2"
    assert preset_for(weights["free"]) == "PartA2_free"
    with pytest.raises(CheckpointError, match="not an OpenPCDet Part-A2"):
        preset_for({"backbone_3d.conv_input.0.weight": torch.zeros(1)})


def test_convert_command_and_both_apis_agree(tmp_path, weights, capsys):
    """``parta2 convert`` writes a parta2 weights file; ``Detector.from_checkpoint`` on it and
    ``Detector.from_openpcdet`` on the OpenPCDet file detect the same boxes."""
    src = tmp_path / "PartA2_free.pth"
    torch.save({"epoch": 80, "it": 7, "model_state": weights["free"], "version": "pcdet+0.6.0"}, src)
    out = tmp_path / "a2free.pt"
    assert main(["convert", "--from", "openpcdet", str(src), "--out", str(out)]) == 0
    assert "PartA2_free" in capsys.readouterr().out
    points = torch.load(HERE / "fixtures" / "openpcdet_reduced.pt", weights_only=True)["anchor"][
        "input.points"].numpy()[::4]
    a = Detector.from_checkpoint(out, device="cpu").detect(points)
    b = Detector.from_openpcdet(src, device="cpu").detect(points)
    assert a.boxes.shape[0] > 0
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.scores, b.scores)
    assert main(["convert", str(src), "--out", str(tmp_path)]) == 2  # a folder


def test_model_from_openpcdet_with_the_wrong_config_names_the_keys(tmp_path, weights):
    src = tmp_path / "PartA2.pth"
    torch.save({"model_state": weights["anchor"]}, src)
    with pytest.raises(CheckpointError, match="do not fit this config"):
        model_from_openpcdet(src, CONFIGS["free"])


def test_convert_back_to_openpcdet_is_exact(tmp_path, weights, capsys):
    """OpenPCDet -> parta2 -> OpenPCDet through the command gives the original state dict bit
    for bit (``to_openpcdet``'s refusal of parta2-only layers is tested above); config options
    with ``--to`` are a usage error."""
    src = tmp_path / "PartA2_free.pth"
    torch.save({"epoch": 80, "it": 7, "model_state": weights["free"], "version": "pcdet+0.6.0"}, src)
    mid, back = tmp_path / "a2free.pt", tmp_path / "back.pth"
    assert main(["convert", str(src), "--out", str(mid)]) == 0
    assert main(["convert", "--to", "openpcdet", str(mid), "--out", str(back)]) == 0
    assert "OpenPCDet checkpoint" in capsys.readouterr().out
    state, info = read_openpcdet_state(back)
    assert set(state) == set(weights["free"]) and info["version"].startswith("parta2+")
    for k, v in weights["free"].items():
        assert torch.equal(state[k], v), k
    assert main(["convert", "--to", "openpcdet", str(mid), "--out", str(back),
                 "--set", "model.roi_head.score_threshold=0.3"]) == 2


def test_axis_part_frame_weights_are_refused_both_ways(tmp_path, weights):
    """OpenPCDet's part locations are in the box frame: its weights are not read into a model
    with ``point_head.part_frame: axis``, and such weights are not written for OpenPCDet --
    the setting is named, nothing is written."""
    src = tmp_path / "PartA2_free.pth"
    torch.save({"model_state": weights["free"]}, src)
    mid = tmp_path / "a2free_axis.pt"
    assert main(["convert", str(src), "--out", str(mid),
                 "--set", "model.point_head.part_frame=axis"]) == 1
    with pytest.raises(CheckpointError, match="part_frame='axis'"):
        model_from_openpcdet(src, CONFIGS["free"], ["model.point_head.part_frame=axis"])
    assert not mid.exists()
    cfg = load_config(CONFIGS["free"], ["model.point_head.part_frame=axis"])
    save_weights(mid, model=build_model(cfg.model, cfg.class_names), config=config_to_dict(cfg),
                 class_names=cfg.class_names)
    with pytest.raises(CheckpointError, match="part_frame='axis'"):
        export_openpcdet(mid, tmp_path / "back.pth")
    assert main(["convert", "--to", "openpcdet", str(mid), "--out", str(tmp_path / "b.pth")]) == 1
    assert not (tmp_path / "back.pth").exists() and not (tmp_path / "b.pth").exists()
