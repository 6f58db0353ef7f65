"""Exact resume with the real Part-A2 (configs/parta2_anchor_synth_small.yaml on a smaller
grid): GT sampling, augmentation, voxel subsets, BatchNorm, sparse convolutions — stopped
after one step and resumed, it ends bit-identical (CPU) to an uninterrupted two-step run."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.config import load_config
from parta2.engine.train import train

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "parta2_anchor_synth_small.yaml"
SMALL = [  # a smaller grid and stage-II sample: a real step takes seconds on the CPU
    "data.point_cloud_range=[0,-10.24,-3,20.48,10.24,1]", "data.max_voxels_train=2000",
    "model.proposal.train.post_max=64", "model.roi_head.roi_per_image=16",
    "train.epochs=1", "train.batch_size=1", "train.eval_split=", "train.num_workers=0",
    "train.log_every=1", "train.plot=false",
]


@pytest.fixture(scope="module")
def prepared(synth_root):
    from parta2.data.database import build_database

    build_database(synth_root, split="train", progress=False)
    return synth_root


@pytest.mark.slow
def test_real_model_resume_is_bit_exact(prepared, tmp_path):
    cfg = load_config(CONFIG, SMALL)
    assert cfg.data.sampler.enabled and cfg.data.augment.enabled
    full = train(cfg, prepared, tmp_path / "full", progress=False)
    assert full.finished and full.step == 2
    train(cfg, prepared, tmp_path / "cut", progress=False, max_steps=1)
    cut = train(cfg, prepared, tmp_path / "cut", progress=False, resume=True)
    a, b = load_checkpoint(full.last_checkpoint), load_checkpoint(cut.last_checkpoint)
    assert a["model"].keys() == b["model"].keys()
    assert any("running_mean" in k for k in a["model"])  # BatchNorm statistics compared too
    # the final epoch re-estimated the BN statistics (precise BN) in both runs
    assert "BN statistics re-estimated" in (tmp_path / "full" / "log.txt").read_text()
    assert "BN statistics re-estimated" in (tmp_path / "cut" / "log.txt").read_text()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for i, state in a["optimizer"]["state"].items():
        for k, v in state.items():
            assert torch.equal(v, b["optimizer"]["state"][i][k]), (i, k)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_real_model_trains_under_cpu_bf16_autocast(prepared, tmp_path, variant):
    """``train.cpu_bf16`` (autocast, as ``train.amp`` on CUDA): every stage runs and the
    losses are finite — the sparse engine keeps float32, the box targets are not rounded."""
    import json

    config = CONFIG if variant == "anchor" else CONFIG.with_name("parta2_free_synth_small.yaml")
    cfg = load_config(config, SMALL + ["train.cpu_bf16=true"])
    run = train(cfg, prepared, tmp_path / variant, progress=False)
    assert run.finished and run.step == 2
    rows = [json.loads(line) for line in (tmp_path / variant / "metrics.jsonl").read_text().splitlines()]
    losses = [v for r in rows if r["kind"] == "train" for v in r["loss"].values()]
    assert len(losses) >= 2 * 7 and all(torch.isfinite(torch.tensor(v)) for v in losses)
    assert all(r["loss"]["total"] > 0 for r in rows if r["kind"] == "train")
