"""Checkpoints: atomic writes, corruption and mismatch give CheckpointError."""

from __future__ import annotations

import os

import pytest
import torch
from engine_toy import ToyModel, toy_components, toy_config

from parta2.engine.checkpoint import (
    atomic_save,
    capture_rng_state,
    load_checkpoint,
    load_model_state,
    restore_rng_state,
    save_checkpoint,
)
from parta2.engine.config import config_to_dict
from parta2.engine.train import train
from parta2.errors import CheckpointError


@pytest.fixture
def ckpt(tmp_path):
    model = ToyModel()
    path = tmp_path / "c.pt"
    save_checkpoint(path, model=model, config=config_to_dict(toy_config()), class_names=["Car"],
                    progress={"epoch": 1, "batch_in_epoch": 0, "step": 6})
    return path, model


def test_round_trip(ckpt):
    path, model = ckpt
    c = load_checkpoint(path)
    assert c["class_names"] == ["Car"] and c["progress"]["step"] == 6
    other = ToyModel()
    load_model_state(other, c)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                 other.state_dict().values()))


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "garbage"])
def test_corrupt_file_is_a_clear_error(ckpt, damage):
    path, model = ckpt
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":  # inside tensor data: torch's reader does not notice, the digest does
        at = raw.find(model.state_dict()["mlp.0.weight"].numpy().tobytes())
        assert at > 0
        raw[at + 100] ^= 0x01
    elif damage == "empty":
        raw = bytearray()
    else:
        raw = bytearray(os.urandom(4096))
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=str(path.name)):
        load_checkpoint(path)


def test_not_a_parta2_checkpoint(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a parta2 checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_model_mismatch_names_the_keys(ckpt):
    path, _ = ckpt
    c = load_checkpoint(path)
    model = ToyModel()
    model.box = torch.nn.Linear(8, 9)  # different shape
    model.extra = torch.nn.Linear(2, 2)  # missing from the checkpoint
    with pytest.raises(CheckpointError, match=r"does not match.*extra.*box\.weight"):
        load_model_state(model, c, source=path)


def test_failed_write_keeps_the_old_file(ckpt):
    path, _ = ckpt
    before = path.read_bytes()
    with pytest.raises(Exception):  # noqa: B017 - pickling a lambda fails midway
        atomic_save({"a": torch.zeros(1000), "b": lambda: 0}, path)
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left


def test_a_checkpoint_gets_the_mode_open_would_give_it(tmp_path):
    import os
    import stat

    old = os.umask(0o027)
    try:
        atomic_save({"a": torch.zeros(3)}, tmp_path / "last.pt")
    finally:
        os.umask(old)
    # not mkstemp's 0600: the group may read a checkpoint in a shared run folder
    assert stat.S_IMODE((tmp_path / "last.pt").stat().st_mode) == 0o640


def test_rng_state_round_trip():
    import random

    import numpy as np

    state = capture_rng_state()
    a = (random.random(), np.random.rand(), torch.rand(1))
    restore_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1)) == a


def test_resume_from_corrupt_last_checkpoint(tmp_path):
    comps = toy_components()
    res = train(toy_config(), tmp_path, tmp_path / "run", components=comps, max_steps=2,
                progress=False)
    res.last_checkpoint.write_bytes(res.last_checkpoint.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="last.pt"):
        train(toy_config(), tmp_path, tmp_path / "run", components=comps, resume=True,
              progress=False)


def test_resume_without_checkpoint_and_refusing_to_overwrite(tmp_path):
    comps = toy_components()
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(toy_config(), tmp_path, tmp_path / "run", components=comps, resume=True,
              progress=False)
    train(toy_config(), tmp_path, tmp_path / "run2", components=comps, max_steps=1, progress=False)
    from parta2.errors import Parta2Error

    with pytest.raises(Parta2Error, match="--resume"):
        train(toy_config(), tmp_path, tmp_path / "run2", components=comps, progress=False)
