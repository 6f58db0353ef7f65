"""evaluate_folders and the ``parta2 eval`` command on label/result folders."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from parta2.cli import main
from parta2.data.kitti import write_label, write_split
from parta2.errors import DataFormatError
from parta2.eval.kitti import evaluate, evaluate_folders

TOL = 1e-4


@pytest.fixture
def folders(tmp_path, ref):
    """D41 written as label_2/ and results/ (frame 40's result file is empty)."""
    gts, dets = ref.d41()
    gt_dir, det_dir = tmp_path / "label_2", tmp_path / "results"
    for i, (g, d) in enumerate(zip(gts, dets)):
        write_label(gt_dir / f"{i:06d}.txt", g)
        write_label(det_dir / f"{i:06d}.txt", d if i < 40 else [])
    return gt_dir, det_dir, gts, dets


def test_folders_equal_in_memory(folders):
    gt_dir, det_dir, gts, dets = folders
    result = evaluate_folders(gt_dir, det_dir)
    dets[40] = []  # empty result file = no detections
    assert result == evaluate(gts, dets)
    assert result["Car"]["AP_R40"]["3d"] == pytest.approx([97.5] * 3, abs=TOL)
    (det_dir / "000040.txt").unlink()  # missing = no detections, when asked for
    assert evaluate_folders(gt_dir, det_dir, missing_as_empty=True) == result


def test_split_file_selects_frames(folders, tmp_path):
    gt_dir, det_dir, _, _ = folders
    write_split(tmp_path / "val.txt", [f"{i:06d}" for i in range(5)])
    result = evaluate_folders(gt_dir, det_dir, split_file=tmp_path / "val.txt", classes=["Car"])
    assert list(result) == ["Car", "Car@relaxed"]
    assert result["Car"]["AP_R40"]["bbox"] == pytest.approx([10.0] * 3, abs=TOL)
    write_split(tmp_path / "bad.txt", ["000000", "999999"])
    with pytest.raises(FileNotFoundError, match="999999.txt"):
        evaluate_folders(gt_dir, det_dir, split_file=tmp_path / "bad.txt")


def test_truncated_result_line_names_file_and_line(folders):
    gt_dir, det_dir, _, _ = folders
    path = det_dir / "000003.txt"
    path.write_text(path.read_text() + path.read_text()[:40] + "\n")
    with pytest.raises(DataFormatError, match=r"000003.txt:2: expected 16 fields"):
        evaluate_folders(gt_dir, det_dir)
    path.write_text(path.read_text().split(" 0.97")[0] + "\n")  # score dropped: 15 fields
    with pytest.raises(DataFormatError, match=r"000003.txt:1: expected 16 fields, got 15"):
        evaluate_folders(gt_dir, det_dir)


def test_missing_or_empty_folders(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "det").mkdir()
    with pytest.raises(DataFormatError, match="no label files"):
        evaluate_folders(tmp_path / "gt", tmp_path / "det")
    with pytest.raises(FileNotFoundError, match="detection result folder not found"):
        evaluate_folders(tmp_path / "gt", tmp_path / "nope")


def test_cli_eval_prints_table_and_writes_json(folders, tmp_path, capsys):
    gt_dir, det_dir, _, _ = folders
    out = tmp_path / "m" / "metrics.json"
    rc = main(["eval", "--gt", str(gt_dir), "--det", str(det_dir), "--classes", "Car,Pedestrian",
               "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Car AP@0.70, 0.70, 0.70:" in text and "Pedestrian AP_R40@0.50, 0.25, 0.25:" in text
    data = json.loads(out.read_text())
    assert data["Car"]["min_overlap"] == {"bbox": 0.7, "bev": 0.7, "3d": 0.7}
    assert data["Car"]["AP_R40"]["bev"] == pytest.approx([97.5] * 3, abs=TOL)


def test_cli_eval_truncated_line_exits_1(folders):
    gt_dir, det_dir, _, _ = folders
    path = det_dir / "000007.txt"
    path.write_text(path.read_text()[:30] + "\n")
    proc = subprocess.run([sys.executable, "-m", "parta2", "eval", "--gt", str(gt_dir),
                           "--det", str(det_dir)], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "000007.txt:1: expected 16 fields" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_eval_unknown_class_exits_1(folders, capsys):
    gt_dir, det_dir, _, _ = folders
    assert main(["eval", "--gt", str(gt_dir), "--det", str(det_dir), "--classes", "Bus"]) == 1
    assert "unknown KITTI class 'Bus'" in capsys.readouterr().err
