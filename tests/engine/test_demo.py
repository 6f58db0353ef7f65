"""parta2 demo --fast: the whole loop (synth -> prepare -> train -> evaluate -> pictures)."""

from __future__ import annotations

import json

import pytest

from parta2.engine.demo import run_demo
from parta2.errors import Parta2Error


@pytest.mark.slow
def test_fast_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert run_demo(out, fast=True) == 0
    text = capsys.readouterr().out
    assert "Car 3D AP (R40, moderate)" in text
    for name in ("kitti_table.txt", "summary.txt", "run/checkpoints/last.pt", "run/loss.png",
                 "eval/metrics.json"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert "Car/AP_R40/3d/moderate" in metrics["flat"] and metrics["recall"]
    assert list((out / "pictures").glob("*_bev.png"))
    assert len(list((out / "eval" / "data").glob("*.txt"))) == metrics["num_frames"]


def test_demo_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(Parta2Error, match="not a previous demo"):
        run_demo(tmp_path, fast=True)
    assert (tmp_path / "precious.txt").read_text() == "keep me"
