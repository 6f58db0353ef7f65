"""Exact resume: stop after k steps, resume, finish == an uninterrupted run (bit-exact, CPU)."""

from __future__ import annotations

import pytest
import torch
from engine_toy import params_of, toy_components, toy_config

from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.train import train


def _assert_same_checkpoints(a, b):
    ca, cb = load_checkpoint(a), load_checkpoint(b)
    assert ca["model"].keys() == cb["model"].keys()
    for k in ca["model"]:
        assert torch.equal(ca["model"][k], cb["model"][k]), k
    sa, sb = ca["optimizer"]["state"], cb["optimizer"]["state"]
    for i in sa:
        for k in sa[i]:
            assert torch.equal(sa[i][k], sb[i][k]), (i, k)
    assert ca["scheduler"] == cb["scheduler"]
    assert ca["progress"]["step"] == cb["progress"]["step"]
    assert torch.equal(ca["rng"][0]["torch"], cb["rng"][0]["torch"])


@pytest.mark.parametrize("k, loader_generator", [
    (4, True), (6, True), (13, True),  # mid-epoch, at an epoch boundary, mid-epoch 3
    (4, False),  # regression: loaders without a generator draw from the global torch RNG
])
def test_resume_is_bit_exact(tmp_path, uninterrupted, k, loader_generator):
    comps = toy_components(loader_generator=loader_generator)
    res = train(toy_config(), tmp_path, tmp_path / "run", components=comps, max_steps=k,
                progress=False)
    assert not res.finished and res.step == k
    res = train(toy_config(), tmp_path, tmp_path / "run", components=comps, resume=True,
                progress=False)
    assert res.finished and res.step == 18
    _assert_same_checkpoints(res.last_checkpoint, uninterrupted)


def test_resume_twice_with_workers_and_onecycle(tmp_path):
    """Data-loader workers and the one-cycle schedule keep exactness; two interruptions."""
    over = ["train.num_workers=1", "train.schedule=onecycle", "train.optimizer=adamw",
            "train.epochs=2"]
    full = train(toy_config(over), tmp_path, tmp_path / "full", components=toy_components(),
                 progress=False)
    for k in (3, 8, None):
        res = train(toy_config(over), tmp_path, tmp_path / "cut", components=toy_components(),
                    max_steps=k, resume=k != 3, progress=False)
    assert res.finished
    a, b = params_of(full.last_checkpoint), params_of(res.last_checkpoint)
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_evaluation_does_not_move_the_training_streams(tmp_path, uninterrupted):
    """Evaluating every epoch (eval mode, its own loader) leaves training bit-identical."""
    res = train(toy_config(["train.eval_split=val", "train.eval_every=1"]), tmp_path,
                tmp_path / "run", components=toy_components(), progress=False)
    assert (tmp_path / "run" / "eval" / "epoch_003").is_dir()
    a, b = params_of(res.last_checkpoint), params_of(uninterrupted)
    assert all(torch.equal(a[n], b[n]) for n in a)
