"""A whole (toy-model) run on real synthetic KITTI data: run-folder outputs, eval, best.pt,
non-finite steps, stop requests."""

from __future__ import annotations

import json

import pytest
from engine_toy import toy_components, toy_config, toy_model_on_real_data

from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.runlog import read_metrics
from parta2.engine.train import TrainingError, train

REAL = ["data.sampler.enabled=false", "train.eval_split=val", "train.eval_every=0",
        "train.plot=true", "train.epochs=2", "train.batch_size=1"]


def test_run_folder(synth_root, tmp_path):
    run = tmp_path / "run"
    res = train(toy_config(REAL), synth_root, run, components=toy_model_on_real_data(),
                progress=False)
    assert res.finished and res.step == 4  # 2 epochs x 2 train frames
    for name in ("config.yaml", "log.txt", "metrics.jsonl", "loss.png", "ap.png",
                 "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).is_file(), name
    recs = read_metrics(run / "metrics.jsonl")
    train_recs = [r for r in recs if r["kind"] == "train"]
    evals = [r for r in recs if r["kind"] == "eval"]
    assert [r["step"] for r in train_recs] == [1, 2, 3, 4]
    assert {"seg", "roi_box", "total"} <= set(train_recs[0]["loss"])
    assert [r["epoch"] for r in evals] == [1]  # eval_every 0: after the last epoch only
    assert "Car/AP_R40/3d/moderate" in evals[0]["metrics"]
    folder = run / "eval" / "epoch_002"
    assert json.loads((folder / "metrics.json").read_text())["num_frames"] == 2
    assert len(list((folder / "data").glob("*.txt"))) == 2
    ckpt = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ckpt["progress"]["epoch"] == 2 and ckpt["metrics"] == evals[-1]["metrics"]
    assert "finished 2 epochs" in (run / "log.txt").read_text()


def test_nonfinite_loss_is_skipped_then_aborts(tmp_path):
    # the loss turns NaN from the 3rd forward on: 2 good steps, then 3 skipped, then abort
    comps = toy_components(nan_after=2)
    cfg = toy_config(["train.max_nonfinite_steps=3"])
    with pytest.raises(TrainingError, match="3 consecutive steps"):
        train(cfg, tmp_path, tmp_path / "run", components=comps, progress=False)
    log = (tmp_path / "run" / "log.txt").read_text()
    assert log.count("step skipped") == 3 and "step 3: non-finite" in log


def test_resume_truncates_metrics_past_the_checkpoint(tmp_path):
    comps = toy_components()
    train(toy_config(["train.checkpoint_every=2"]), tmp_path, tmp_path / "run", components=comps,
          max_steps=5, progress=False)  # last.pt at step 5 (the stop), records up to 5
    ck = tmp_path / "run" / "checkpoints" / "last.pt"
    # pretend the process died after step 5 but the checkpoint on disk is from step 4
    train(toy_config(["train.checkpoint_every=2"]), tmp_path, tmp_path / "other",
          components=comps, max_steps=4, progress=False)
    ck.write_bytes((tmp_path / "other" / "checkpoints" / "last.pt").read_bytes())
    res = train(toy_config(["train.checkpoint_every=2"]), tmp_path, tmp_path / "run",
                components=comps, resume=True, progress=False)
    steps = [r["step"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl")]
    assert steps == list(range(1, res.step + 1))
