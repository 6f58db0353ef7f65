"""Issue 19, part F: the metric on folders is never silently wrong (``parta2 eval``), and
``parta2 evaluate`` checks its split before running a model. Every case goes through the CLI."""

from __future__ import annotations

import json

import pytest

from parta2.cli import main
from parta2.data.kitti import KittiObject, write_label, write_split, write_velodyne
from parta2.eval.kitti import evaluate, evaluate_folders

N = 6


def _gt(cls="Car", x=0.0):
    return KittiObject(cls, 0.0, 0, 0.0, [100, 100, 200, 200], [1.5, 1.6, 4.0], [x, 1.5, 20.0], 0.0)


def _det(score, cls="Car", x=0.1):
    return KittiObject(cls, 0.0, 0, 0.0, [100, 100, 200, 200], [1.5, 1.6, 4.0], [x, 1.5, 20.0],
                       0.0, score)


@pytest.fixture
def folders(tmp_path):
    """label_2/ and results/ of N frames, one car and its detection each."""
    gt_dir, det_dir = tmp_path / "label_2", tmp_path / "results"
    for i in range(N):
        write_label(gt_dir / f"{i:06d}.txt", [_gt()])
        write_label(det_dir / f"{i:06d}.txt", [_det(0.9 - 0.1 * i)])
    return gt_dir, det_dir


def _eval(capsys, gt, det, *extra):
    rc = main(["eval", "--gt", str(gt), "--det", str(det), "--classes", "Car", *extra])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def test_complete_folders_say_what_was_evaluated(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--json", str(tmp_path / "m.json"))
    assert rc == 0, err
    first = out.splitlines()[0]
    assert first == (f"evaluated {N} frames (ids from every label file in {gt_dir}), "
                     "classes Car")
    assert out.splitlines()[1] == "Car AP@0.70, 0.70, 0.70:"
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["frames"] == N and data["classes"] == ["Car"]
    assert data["missing_as_empty"] is False and data["missing_results"] == []
    expect = evaluate([[_gt()]] * N, [[_det(0.9 - 0.1 * i)] for i in range(N)], ["Car"])
    assert data["Car"] == expect["Car"]  # the numbers are those of the in-memory metric


def test_missing_result_files_are_an_error(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    complete = evaluate_folders(gt_dir, det_dir, classes=["Car"])
    for i in (3, 4, 5):
        (det_dir / f"{i:06d}.txt").unlink()
    rc, out, err = _eval(capsys, gt_dir, det_dir)
    assert rc == 1 and out == ""
    assert f"3 of {N} frames have no result file in {det_dir}: 000003.txt, 000004.txt, " \
           "000005.txt" in err
    assert "--missing-as-empty" in err and "use --split" in err
    # explicitly asked for: missing means no detections, and the output says so
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--missing-as-empty",
                         "--json", str(tmp_path / "m.json"))
    assert rc == 0, err
    assert "3 missing result files counted as no detections" in out.splitlines()[0]
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["missing_as_empty"] is True
    assert data["missing_results"] == ["000003", "000004", "000005"]
    assert data["Car"]["AP_R40"]["3d"][1] < complete["Car"]["AP_R40"]["3d"][1]


def test_many_missing_files_list_the_first_few(tmp_path, capsys):
    gt_dir, det_dir = tmp_path / "gt", tmp_path / "det"
    for i in range(12):
        write_label(gt_dir / f"{i:06d}.txt", [_gt()])
    write_label(det_dir / "000000.txt", [_det(0.9)])
    rc, _, err = _eval(capsys, gt_dir, det_dir)
    assert rc == 1
    assert "11 of 12 frames have no result file" in err and "(6 more)" in err
    assert "000011.txt" not in err


def test_full_label_folder_without_split_asks_for_split(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    for i in range(N, 2 * N):  # the label folder has more frames than the results cover
        write_label(gt_dir / f"{i:06d}.txt", [_gt()])
    rc, _, err = _eval(capsys, gt_dir, det_dir)
    assert rc == 1 and f"{N} of {2 * N} frames have no result file" in err
    assert "every label file of --gt" in err and "use --split" in err
    write_split(tmp_path / "val.txt", [f"{i:06d}" for i in range(N)])
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path / "val.txt"))
    assert rc == 0, err
    assert out.startswith(f"evaluated {N} frames (ids from split {tmp_path / 'val.txt'})")


def test_empty_result_folder(folders, tmp_path, capsys):
    gt_dir, _ = folders
    empty = tmp_path / "empty"
    empty.mkdir()
    for extra in ([], ["--missing-as-empty"]):
        rc, _, err = _eval(capsys, gt_dir, empty, *extra)
        assert rc == 1 and f"{empty}: no result files (*.txt)" in err


def test_evaluate_output_folder_instead_of_its_data(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    out = tmp_path / "evalout"
    out.mkdir()
    det_dir.rename(out / "data")
    rc, _, err = _eval(capsys, gt_dir, out)
    assert rc == 1 and f"did you mean {out / 'data'}" in err


def test_unpadded_result_names(folders, capsys):
    gt_dir, det_dir = folders
    for i in range(N):
        (det_dir / f"{i:06d}.txt").rename(det_dir / f"{i}.txt")
    for extra in ([], ["--missing-as-empty"]):
        rc, _, err = _eval(capsys, gt_dir, det_dir, *extra)
        assert rc == 1
        assert "no result file name matches a frame id, e.g. result 0.txt but frame id 000000" in err
        assert "unpadded" in err


def test_extra_result_files_are_ignored_and_counted(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    write_label(det_dir / "000100.txt", [_det(0.5)])
    write_label(det_dir / "000101.txt", [_det(0.5)])
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--json", str(tmp_path / "m.json"))
    assert rc == 0, err
    assert "2 result files of frames not in the list ignored" in out.splitlines()[0]
    assert json.loads((tmp_path / "m.json").read_text())["ignored_results"] == 2


def test_result_file_as_ground_truth_is_refused(folders, capsys):
    gt_dir, det_dir = folders
    write_label(gt_dir / "000002.txt", [_gt(), _det(0.3)])
    text = (gt_dir / "000002.txt").read_text()
    (gt_dir / "000002.txt").write_text("\n" + text)  # the line number counts the blank line
    rc, _, err = _eval(capsys, gt_dir, det_dir)
    assert rc == 1
    assert f"{gt_dir / '000002.txt'}:3: 16 fields (a score): a result file given as ground " \
           "truth" in err
    rc, _, err = _eval(capsys, det_dir, gt_dir)  # swapped
    assert rc == 1 and "16 fields (a score)" in err and "swapped" in err


def test_unknown_class_names_warn_once_per_name(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    write_label(gt_dir / "000001.txt", [_gt(), _gt("Bus", 5.0)])
    write_label(gt_dir / "000002.txt", [_gt(), _gt("Bus", 5.0), _gt("dontcare", 9.0)])
    write_label(det_dir / "000003.txt", [_det(0.6), _det(0.2, "Vehicle", 5.0)])
    write_label(det_dir / "000004.txt", [_det(0.5), _det(0.2, "car", 5.0)])  # case: a KITTI type
    rc, _, err = _eval(capsys, gt_dir, det_dir)
    assert rc == 0
    assert err.count("warning:") == 2
    assert "2 object(s) of type 'Bus' (first in " in err and "000001.txt" in err
    assert "1 object(s) of type 'Vehicle'" in err and "nor DontCare" in err


def test_class_without_ground_truth_warns(folders, capsys):
    gt_dir, det_dir = folders
    rc = main(["eval", "--gt", str(gt_dir), "--det", str(det_dir), "--classes", "Car,Cyclist"])
    err = capsys.readouterr().err
    assert rc == 0 and "warning: no Cyclist in the ground truth of the 6 evaluated frames" in err


def test_json_path_checked_before_computing(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    (tmp_path / "adir").mkdir()
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--json", str(tmp_path / "adir"))
    assert rc == 2 and out == ""  # a usage error, and no table printed first
    assert f"--json {tmp_path / 'adir'}: is a folder" in err
    (tmp_path / "afile").write_text("x")
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--json", str(tmp_path / "afile" / "m.json"))
    assert rc == 2 and out == "" and "is a file, not a folder" in err
    rc, out, err = _eval(capsys, gt_dir, det_dir, "--json", str(tmp_path / "new" / "m.json"))
    assert rc == 0 and (tmp_path / "new" / "m.json").is_file()  # the parent is created


def test_folders_that_are_files_or_the_same(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    rc, _, err = _eval(capsys, gt_dir / "000000.txt", det_dir)
    assert rc == 1 and "--gt" in err and "is a file, not a folder" in err
    rc, _, err = _eval(capsys, gt_dir, det_dir / "000000.txt")
    assert rc == 1 and "--det" in err and "is a file, not a folder" in err
    rc, _, err = _eval(capsys, gt_dir, gt_dir)
    assert rc == 1 and "--gt and --det are the same folder" in err
    rc, _, err = _eval(capsys, tmp_path, det_dir)  # the parent of label_2
    assert rc == 1 and "no label files" in err and f"did you mean {gt_dir}" in err


def test_bad_split_files(folders, tmp_path, capsys):
    gt_dir, det_dir = folders
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path / "nope.txt"))
    assert rc == 1 and f"split file not found: {tmp_path / 'nope.txt'}" in err
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path))
    assert rc == 1 and "is a folder, not a split file" in err
    write_split(tmp_path / "empty.txt", [])
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path / "empty.txt"))
    assert rc == 1 and "the split names no frames" in err
    write_split(tmp_path / "dup.txt", ["000001", "000002", "000001"])
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path / "dup.txt"))
    assert rc == 1 and "frame id 000001 appears more than once" in err
    write_split(tmp_path / "far.txt", ["000001", "000042"])
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", str(tmp_path / "far.txt"))
    assert rc == 1 and "1 of 2 frames" in err and "no label file" in err and "000042.txt" in err


def test_split_name_instead_of_file_gets_a_hint(tmp_path, capsys, monkeypatch):
    gt_dir = tmp_path / "root" / "training" / "label_2"
    det_dir = tmp_path / "det"
    write_label(gt_dir / "000000.txt", [_gt()])
    write_label(det_dir / "000000.txt", [_det(0.9)])
    write_split(tmp_path / "root" / "ImageSets" / "val.txt", ["000000"])
    monkeypatch.chdir(tmp_path)
    rc, _, err = _eval(capsys, gt_dir, det_dir, "--split", "val")
    assert rc == 1 and "split file not found: val" in err
    assert f"e.g. {tmp_path / 'root' / 'ImageSets' / 'val.txt'}" in err


# --------------------------------------------------------------------------- parta2 evaluate


@pytest.fixture
def layout(tmp_path):
    """A KITTI-layout root of 2 frames (no model needed: the checks run before it loads)."""
    root = tmp_path / "data"
    for fid in ("000000", "000001"):
        write_velodyne(root / "training" / "velodyne" / f"{fid}.bin", [[5.0, 0.0, 0.0, 0.5]])
        (root / "training" / "calib").mkdir(parents=True, exist_ok=True)
        (root / "training" / "calib" / f"{fid}.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        write_label(root / "training" / "label_2" / f"{fid}.txt", [_gt()])
    write_split(root / "ImageSets" / "val.txt", ["000000", "000001"])
    return root


def _evaluate(capsys, root, split, out, checkpoint="no_such.pt"):
    rc = main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(root),
               "--split", split, "--out", str(out)])
    out_, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, err


def test_evaluate_empty_split_is_an_error(layout, tmp_path, capsys):
    write_split(layout / "ImageSets" / "empty.txt", [])
    rc, err = _evaluate(capsys, layout, "empty", tmp_path / "out")
    assert rc == 1 and "split 'empty' names no frames" in err


def test_evaluate_checks_every_frame_before_the_model(layout, tmp_path, capsys):
    write_split(layout / "ImageSets" / "val.txt", ["000000", "000007", "000001", "000008"])
    (layout / "training" / "calib" / "000001.txt").unlink()
    rc, err = _evaluate(capsys, layout, "val", tmp_path / "out")
    assert rc == 1
    assert "split 'val': 3 of 4 frames lack their files: " in err
    assert str(layout / "training" / "velodyne" / "000007.bin") in err
    assert "no_such.pt" not in err  # the inputs were refused before the checkpoint was read
    # complete inputs go on to the checkpoint (which here does not exist)
    write_split(layout / "ImageSets" / "val.txt", ["000000"])
    rc, err = _evaluate(capsys, layout, "val", tmp_path / "out")
    assert rc == 1 and "no_such.pt" in err


def test_evaluate_out_that_is_a_file(layout, tmp_path, capsys):
    (tmp_path / "out").write_text("x")
    rc, err = _evaluate(capsys, layout, "val", tmp_path / "out")
    assert rc == 1 and "is a file, not a folder" in err


def test_evaluate_with_no_frame_read_is_an_error(layout, tmp_path, capsys, monkeypatch):
    import parta2.cli.evaluate as cli_evaluate

    def stub(result):
        def fake(checkpoint, data, split, out, device=None):
            return result
        return fake

    monkeypatch.setattr(cli_evaluate, "evaluate_checkpoint",
                        stub({"num_frames": 0, "kitti": None, "seconds_per_frame": None}))
    rc, err = _evaluate(capsys, layout, "val", tmp_path / "out")
    assert rc == 1 and "every frame was skipped as bad" in err
    monkeypatch.setattr(cli_evaluate, "evaluate_checkpoint",
                        stub({"num_frames": 2, "kitti": None, "seconds_per_frame": 0.1}))
    assert main(["evaluate", "--checkpoint", "c.pt", "--data", str(layout), "--split", "test",
                 "--out", str(tmp_path / "out")]) == 0
    assert "split 'test' has no labels: result files written, no KITTI metric" in \
        capsys.readouterr().out
