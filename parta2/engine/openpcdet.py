"""Trained OpenPCDet Part-A2 checkpoints as parta2 models (``parta2 convert --from openpcdet``).

An OpenPCDet checkpoint (``tools/train.py``'s ``checkpoint_epoch_*.pth``, the model zoo's
``PartA2_7940.pth`` / ``PartA2_free_7872.pth``) is a dict ``{"epoch", "it", "model_state",
"optimizer_state", "version"}`` (a bare state dict is accepted too). It is read with
``torch.load(weights_only=True)`` — tensors and plain data only, no code runs — and its
``model_state`` is mapped onto the model of an OpenPCDet preset config
(:mod:`parta2.model.openpcdet`: strict, every key used and every weight filled). The
preset is picked from the keys (``dense_head.*``: ``PartA2.yaml``; ``point_head.box_layers.*``:
``PartA2_free.yaml``) unless a config is given. docs/openpcdet.md has the mapping and the
equivalence tests.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from parta2.engine.build import SkipRandomInit
from parta2.engine.checkpoint import (
    CheckpointError,
    atomic_save,
    is_zip_file,
    load_checkpoint,
    save_weights,
)
from parta2.engine.config import Config, config_to_dict, load_config
from parta2.errors import Parta2Error
from parta2.model.builder import build_model
from parta2.model.openpcdet import OpenPCDetKeyError, from_openpcdet, to_openpcdet
from parta2.version import __version__

__all__ = ["PRESETS", "read_openpcdet_state", "preset_for", "model_from_openpcdet",
           "convert_openpcdet", "export_openpcdet"]

_CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: preset name -> the config file of a parta2 checkout.
PRESETS = {"PartA2": _CONFIGS / "openpcdet_parta2_kitti.yaml",
           "PartA2_free": _CONFIGS / "openpcdet_parta2_free_kitti.yaml"}


def read_openpcdet_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """``(model_state, info)`` of an OpenPCDet checkpoint; ``info`` holds its ``epoch``,
    ``it`` and ``version`` where present.

    Raises:
        CheckpointError: unreadable, not a checkpoint, or holding more than tensors and
            plain data (``weights_only`` refuses to run code from a file).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such OpenPCDet checkpoint")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=is_zip_file(path))
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise CheckpointError(
            f"{path}: cannot read it as an OpenPCDet checkpoint with weights_only loading "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from exc
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: holds a {type(obj).__name__}, not a checkpoint dict")
    state = obj.get("model_state", obj)
    if not isinstance(state, dict) or not state or not all(
            isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: no model_state of tensors (keys: {sorted(obj)[:8]})")
    info = {k: obj[k] for k in ("epoch", "it", "version") if k in obj}
    return dict(state), info


def preset_for(state: dict[str, torch.Tensor]) -> str:
    """``"PartA2"`` or ``"PartA2_free"`` from the state dict's keys."""
    if any(k.startswith("dense_head.") for k in state):
        return "PartA2"
    if any(k.startswith("point_head.box_layers.") for k in state):
        return "PartA2_free"
    raise CheckpointError("not an OpenPCDet Part-A2 state dict: neither dense_head.* "
                          "(PartA2.yaml) nor point_head.box_layers.* (PartA2_free.yaml) keys")


def _preset_config(name: str, overrides: list[str] | None) -> Config:
    path = PRESETS[name]
    if not path.is_file():
        raise Parta2Error(f"preset config {path} not found: pass --config (configs/ of a "
                          "parta2 checkout)")
    return load_config(path, overrides)


def model_from_openpcdet(path: str | Path, config: str | Path | Config | None = None,
                         overrides: list[str] | None = None) -> tuple[nn.Module, Config, dict]:
    """``(model in eval mode, its config, checkpoint info)`` of an OpenPCDet checkpoint.

    Args:
        config: a parta2 config (path or :class:`Config`) of the same architecture; None picks
            the preset from the keys.
        overrides: ``--set``-style overrides applied to the config (e.g. test thresholds).
    Raises:
        CheckpointError: an unreadable file, or weights that do not fit the config (the
            message lists every key that does not match).
    """
    state, info = read_openpcdet_state(path)
    if config is None:
        info["preset"] = preset_for(state)
        cfg = _preset_config(info["preset"], overrides)
    elif isinstance(config, Config):
        cfg = config
    else:
        cfg = load_config(config, overrides)
    _check_part_frame(cfg.model.point_head.part_frame, path)
    with SkipRandomInit():  # every weight comes from the checkpoint (strict load)
        model = build_model(cfg.model, cfg.class_names)
    try:
        model.load_state_dict(from_openpcdet(state, model.state_dict()), strict=True)
    except OpenPCDetKeyError as exc:
        raise CheckpointError(f"{path}: the OpenPCDet weights do not fit this config\n{exc}") from exc
    return model.eval(), cfg, info


def convert_openpcdet(path: str | Path, out: str | Path, config: str | Path | None = None,
                      overrides: list[str] | None = None) -> dict:
    """Write ``out``, a parta2 weights-only checkpoint of OpenPCDet checkpoint ``path``
    (``parta2 detect`` / ``evaluate`` / ``Detector.from_checkpoint`` read it). Returns the
    checkpoint info (epoch, version, preset)."""
    model, cfg, info = model_from_openpcdet(path, config, overrides)
    progress = {"source": "openpcdet", **{k: v if isinstance(v, int | str) else str(v)
                                          for k, v in info.items()}}
    save_weights(out, model=model, config=config_to_dict(cfg), class_names=cfg.class_names,
                 progress=progress)
    return info


def _check_part_frame(frame: str, path: str | Path) -> None:
    """OpenPCDet's part locations are in the box frame; weights of the other frame, either
    way, would give wrong stage-II inputs without an error."""
    if frame != "box":
        raise CheckpointError(
            f"{path}: model.point_head.part_frame={frame!r}; OpenPCDet's part locations are in "
            "the box frame (part_frame 'box'), so these weights would pool wrong part "
            "locations in stage II")


def export_openpcdet(path: str | Path, out: str | Path) -> dict:
    """Write ``out``, an OpenPCDet checkpoint (``{"epoch", "it", "model_state", "version"}``,
    no optimizer state: for inference or fine-tuning from scratch) of parta2 checkpoint
    ``path``, whose model must be one of the OpenPCDet presets' architectures. Returns what
    was written besides the weights.

    Raises:
        CheckpointError: the model has a layer OpenPCDet's models do not (the message lists
            the keys), or was trained with part locations OpenPCDet does not read
            (``model.point_head.part_frame`` other than ``"box"``).
    """
    ckpt = load_checkpoint(path, for_inference=True)
    progress = ckpt.get("progress", {})
    _check_part_frame(ckpt["config"].get("model", {}).get("point_head", {}).get("part_frame", "box"),
                      path)
    try:
        state = to_openpcdet(ckpt["model"])
    except OpenPCDetKeyError as exc:
        raise CheckpointError(f"{path}: not an OpenPCDet architecture\n{exc}") from exc
    info = {"epoch": int(progress.get("epoch", 0) or 0), "it": int(progress.get("step", 0) or 0),
            "version": f"parta2+{__version__}"}
    atomic_save({**info, "model_state": state}, out)
    return info
