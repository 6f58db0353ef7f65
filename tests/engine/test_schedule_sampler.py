"""LR schedules (per iteration) and the seeded, sharded, resumable sampler."""

from __future__ import annotations

import math

import pytest
import torch

from parta2.engine.config import load_config
from parta2.engine.sampler import SeededSampler
from parta2.engine.train import build_optimizer, build_scheduler


def _lrs(overrides, total=10):
    tcfg = load_config(None, overrides).train
    opt = build_optimizer(torch.nn.Linear(2, 2), tcfg)
    sched = build_scheduler(opt, tcfg, total)
    out = []
    for _ in range(total):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out, opt


def test_cosine_annealing_per_iteration():
    lrs, _ = _lrs(["train.lr=0.001"])
    expect = [0.001 * 0.5 * (1 + math.cos(math.pi * t / 10)) for t in range(10)]
    assert lrs == pytest.approx(expect)
    lrs, _ = _lrs(["train.lr=0.001", "train.warmup_steps=2", "train.min_lr_ratio=0.1"])
    assert lrs[:3] == pytest.approx([1e-4, 5.5e-4, 1e-3])
    assert lrs[-1] > 1e-4 and min(lrs[2:]) == lrs[-1]


def test_onecycle_matches_openpcdet_shape():
    lrs, opt = _lrs(["train.schedule=onecycle", "train.lr=0.01", "train.optimizer=adamw"], 20)
    assert lrs[0] == pytest.approx(0.001)  # lr / div_factor
    assert max(lrs) == pytest.approx(0.01, rel=0.05) and lrs.index(max(lrs)) in (7, 8)
    assert lrs[-1] < 1e-4
    assert isinstance(opt, torch.optim.AdamW)


def test_sampler_shards_pads_and_resumes():
    full = SeededSampler(10, seed=3)
    full.set_epoch(2)
    perm = full.epoch_indices()
    assert sorted(perm) == list(range(10))
    again = SeededSampler(10, seed=3)
    again.set_epoch(2)
    assert again.epoch_indices() == perm  # a function of (seed, epoch)
    again.set_epoch(3)
    assert again.epoch_indices() != perm
    shards = []
    for r in range(3):
        s = SeededSampler(10, seed=3, num_replicas=3, rank=r)
        s.set_epoch(2)
        shards.append(list(s))
        assert len(s) == 4
    padded = perm + perm[:2]
    assert [x for trio in zip(*shards) for x in trio] == padded
    s = SeededSampler(10, seed=3)
    s.set_epoch(2, start=4)
    assert list(s) == perm[4:] and len(s) == 6
    ordered = SeededSampler(5, shuffle=False)
    assert list(ordered) == [0, 1, 2, 3, 4]
