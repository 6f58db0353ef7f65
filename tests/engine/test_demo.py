"""parta2 demo --fast: the whole loop (synth -> prepare -> train -> evaluate -> pictures).

The model is the toy stand-in (tests/engine/engine_toy.py) so that the wiring is
tested in seconds; the real Part-A2 goes through the same train/evaluate/detect
code in test_resume_real_model.py and in ``make demo``.
"""

from __future__ import annotations

import json
import re

import pytest
from engine_toy import ToyModel, toy_model_on_real_data

import parta2.engine.build as engine_build
from parta2.engine.demo import FAST, _config_path, run_demo
from parta2.errors import Parta2Error


def test_fast_demo_end_to_end(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(engine_build, "_build_model", lambda cfg: ToyModel())
    out = tmp_path / "demo"
    assert run_demo(out, fast=True, procs=1) == 0
    text = capsys.readouterr().out
    assert "Car 3D AP (R40, moderate)" in text and str(out / "kitti_table.txt") in text
    for name in ("kitti_table.txt", "summary.txt", "run/checkpoints/last.pt", "run/loss.png",
                 "eval/metrics.json", "data/gt_database"):
        assert (out / name).exists(), name
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert "Car/AP_R40/3d/moderate" in metrics["flat"]
    assert len(list((out / "eval" / "data").glob("*.txt"))) == metrics["num_frames"] == 2
    assert list((out / "pictures").glob("*_bev.png"))
    # the dataset labels only targets the demo's detector can see (its point cloud range)
    from parta2.data.kitti import read_calib, read_label
    from parta2.data.kitti.frame import objects_to_lidar_boxes
    from parta2.engine.config import load_config

    pcr = load_config(_config_path(FAST.config)).data.point_cloud_range
    seen = 0
    for label in (out / "data" / "training" / "label_2").glob("*.txt"):
        objects = [o for o in read_label(label) if o.type != "DontCare"]
        calib = read_calib(label.parent.parent / "calib" / label.name)
        centres = objects_to_lidar_boxes(objects, calib)[:, :2] if objects else []
        for x, y in centres:
            assert pcr[0] <= x < pcr[3] + 1e-3 and pcr[1] - 1e-3 <= y < pcr[4] + 1e-3, (label, x, y)
            seen += 1
    assert seen > 0


def test_demo_epochs_and_precision_override(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(engine_build, "_build_model", lambda cfg: ToyModel())
    out = tmp_path / "demo"
    assert run_demo(out, fast=True, epochs=2, procs=1, sparse_gemm="float32") == 0
    assert "4 training steps" in capsys.readouterr().out  # 2 training frames x 2 epochs
    from parta2.engine.config import load_config

    saved = load_config(out / "run" / "config.yaml")
    assert saved.train.epochs == 2 and saved.model.sparse_gemm == "float32"
    # the demo's own default, over the config's float32
    assert load_config(_config_path(FAST.config)).model.sparse_gemm == "float32"
    assert run_demo(tmp_path / "auto", fast=True, epochs=1, procs=1) == 0
    assert load_config(tmp_path / "auto" / "run" / "config.yaml").model.sparse_gemm == "auto"
    with pytest.raises(Parta2Error, match="--epochs must be >= 1"):
        run_demo(tmp_path / "other", fast=True, epochs=0)


def test_demo_trains_in_two_processes(tmp_path, monkeypatch, capsys):
    # the parent evaluates and draws with the monkeypatched builder; the spawned training
    # processes get the same toy model through picklable components
    monkeypatch.setattr(engine_build, "_build_model", lambda cfg: ToyModel())
    out = tmp_path / "demo"
    assert run_demo(out, fast=True, epochs=2, procs=2, components=toy_model_on_real_data()) == 0
    text = capsys.readouterr().out
    # 2 training frames x 2 epochs = 4 frames, 2 per step
    assert re.search(r"2 training steps \(2 processes x \d+ threads?\)", text), text
    from parta2.engine.checkpoint import load_checkpoint

    ckpt = load_checkpoint(out / "run" / "checkpoints" / "last.pt")
    assert ckpt["progress"]["world_size"] == 2 and ckpt["progress"]["step"] == 2
    assert (out / "eval" / "metrics.json").is_file()
    with pytest.raises(Parta2Error, match="--procs must be >= 1"):
        run_demo(tmp_path / "other", fast=True, procs=0)


def test_demo_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(Parta2Error, match="not a previous demo"):
        run_demo(tmp_path, fast=True)
    assert (tmp_path / "precious.txt").read_text() == "keep me"
