"""Issue 19, part H: a user's mistake gives one line and no traceback (unless ``--debug``);
config files and ``--set`` read the numbers people write and refuse empty files and
duplicate keys; ``parta2 detect`` checks its inputs and says why a cloud gives 0 detections.

Everything goes through ``parta2.cli.main`` in-process; the detect cases use the toy model
of tests/engine (a 2-step toy checkpoint).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "engine"))

from engine_toy import ToyModel, toy_checkpoint_in  # noqa: E402

import parta2.cli as cli  # noqa: E402
import parta2.engine.build as engine_build  # noqa: E402
from parta2.cli import main  # noqa: E402
from parta2.errors import Parta2Error  # noqa: E402

# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def toy_checkpoint(tmp_path_factory) -> Path:
    return toy_checkpoint_in(tmp_path_factory.mktemp("ck"))


@pytest.fixture
def toy_builder(monkeypatch):
    """``parta2 detect`` builds the toy model (the checkpoint holds one)."""
    monkeypatch.setattr(engine_build, "_build_model", lambda cfg: ToyModel())


def _cloud(n: int = 64, seed: int = 0) -> np.ndarray:
    """(n, 4) float32 points inside the default (KITTI) point_cloud_range."""
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(5, 30, n), rng.uniform(-10, 10, n), rng.uniform(-2, 0, n),
                    rng.uniform(0, 1, n)], axis=1)
    return pts.astype(np.float32)


def _detect(ckpt: Path, *inputs, out: Path, extra=()) -> int:
    return main(["detect", "--checkpoint", str(ckpt), *map(str, inputs), "--out", str(out),
                 "--format", "json", "--device", "cpu", *extra])


# --------------------------------------------------------------------------- CLI errors


def test_oserror_is_one_line_naming_the_path(monkeypatch, capsys):
    def fail(args):
        raise PermissionError(13, "Permission denied", "/data/run/metrics.json")

    monkeypatch.setattr(cli, "cmd_synth", fail)
    assert main(["synth", "--out", "x", "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert err == "parta2 synth: error: Permission denied: /data/run/metrics.json\n"


def test_debug_shows_the_traceback_of_a_user_error(monkeypatch, capsys):
    def fail(args):
        raise Parta2Error("the thing is wrong")

    monkeypatch.setattr(cli, "cmd_synth", fail)
    assert main(["synth", "--out", "x", "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip() == "parta2 synth: error: the thing is wrong"
    for argv in (["--debug", "synth", "--out", "x", "--frames", "1"],
                 ["synth", "--out", "x", "--frames", "1", "--debug"]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "Traceback" in err and "Parta2Error: the thing is wrong" in err
        assert err.rstrip().endswith("parta2 synth: error: the thing is wrong")
    monkeypatch.setenv("PARTA2_DEBUG", "1")
    assert main(["synth", "--out", "x", "--frames", "1"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_a_bug_keeps_its_traceback(monkeypatch):
    def bug(args):
        raise ZeroDivisionError("a bug in parta2")

    monkeypatch.setattr(cli, "cmd_synth", bug)
    with pytest.raises(ZeroDivisionError):
        main(["synth", "--out", "x", "--frames", "1"])


def test_error_line_is_not_glued_onto_a_progress_bar(monkeypatch, capsys):
    from tqdm import tqdm

    def fail(args):
        bar = tqdm(total=10, file=sys.stderr, desc="work")
        bar.update(3)
        raise Parta2Error("stopped half way")

    monkeypatch.setattr(cli, "cmd_synth", fail)
    assert main(["synth", "--out", "x", "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert "work" in err  # the bar was drawn ...
    assert "\nparta2 synth: error: stopped half way\n" in err  # ... and the error has its line


def test_eval_json_to_a_directory(tmp_path, capsys):
    gt, det, js = tmp_path / "gt", tmp_path / "det", tmp_path / "out.json"
    gt.mkdir(), det.mkdir(), js.mkdir()
    line = "Car 0.00 0 -1.57 100.0 150.0 300.0 250.0 1.5 1.6 3.9 1.0 1.5 20.0 -1.57"
    (gt / "000000.txt").write_text(line + "\n")
    (det / "000000.txt").write_text(line + " 0.9\n")
    rc = main(["eval", "--gt", str(gt), "--det", str(det), "--json", str(js)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert str(js) in err and err.startswith("parta2 eval: error:")


def test_missing_calibration_is_named(tmp_path, capsys):
    root = tmp_path / "kitti"
    (root / "training" / "velodyne").mkdir(parents=True)
    (root / "training" / "label_2").mkdir()
    (root / "ImageSets").mkdir()
    _cloud().tofile(root / "training" / "velodyne" / "000000.bin")
    (root / "training" / "label_2" / "000000.txt").write_text(
        "Car 0.00 0 -1.57 100.0 150.0 300.0 250.0 1.5 1.6 3.9 1.0 1.5 20.0 -1.57\n")
    (root / "ImageSets" / "train.txt").write_text("000000\n")
    assert main(["prepare", "--data", str(root), "--quiet"]) == 1
    err = capsys.readouterr().err
    want = root / "training" / "calib" / "000000.txt"
    assert f"missing file {want}" in err and "None" not in err


# --------------------------------------------------------------------------- config files, --set


@pytest.fixture
def fake_train(monkeypatch):
    """``parta2 train`` up to its config: the config it would train with, recorded."""
    import parta2.cli.train as cli_train

    seen = []

    class _Result:
        finished = False

    def train(cfg, data, out, **kwargs):
        seen.append(cfg)
        return _Result()

    monkeypatch.setattr(cli_train, "train", train)
    return seen


def _train(config: Path, tmp_path: Path, *sets: str) -> int:
    argv = ["train", "--config", str(config), "--data", str(tmp_path), "--out",
            str(tmp_path / "run")]
    for s in sets:
        argv += ["--set", s]
    return main(argv)


@pytest.mark.parametrize("text, value", [("1e-3", 1e-3), ("1E-3", 1e-3), ("+1.5e-2", 0.015),
                                         (".5", 0.5), ("+.5", 0.5), ("2.5e-4", 2.5e-4),
                                         ("3", 3.0), ("1_0.5", 10.5)])
def test_numbers_people_write(fake_train, tmp_path, capsys, text, value):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"train:\n  lr: {text}\n")
    assert _train(cfg, tmp_path) == 0
    assert fake_train[-1].train.lr == pytest.approx(value)
    cfg.write_text("train:\n  epochs: 2\n")
    assert _train(cfg, tmp_path, f"train.lr={text}") == 0, capsys.readouterr().err
    assert fake_train[-1].train.lr == pytest.approx(value)
    assert fake_train[-1].train.epochs == 2


def test_not_a_number_still_refused(fake_train, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train:\n  epochs: 2\n")
    assert _train(cfg, tmp_path, "train.lr=1e") == 1
    assert "train.lr: expected a number, got '1e'" in capsys.readouterr().err
    assert _train(cfg, tmp_path, "train.epochs=1e3") == 1  # an integer key wants an integer
    assert "train.epochs: expected an integer" in capsys.readouterr().err
    assert not fake_train


def test_empty_config_file_is_refused(fake_train, tmp_path, capsys):
    cfg = tmp_path / "empty.yaml"
    for text in ("", "# only a comment\n\n"):
        cfg.write_text(text)
        assert _train(cfg, tmp_path) == 1
        err = capsys.readouterr().err
        assert f"config file {cfg} is empty" in err and "Traceback" not in err
    assert not fake_train and not (tmp_path / "run").exists()


def test_duplicate_key_is_refused(fake_train, tmp_path, capsys):
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("train:\n  lr: 0.1\n  epochs: 3\n  lr: 0.2\n")
    assert _train(cfg, tmp_path) == 1
    err = capsys.readouterr().err
    assert f"{cfg}:4: duplicate key 'lr' (first given on line 2)" in err
    cfg.write_text("train:\n  lr: 0.1\ntrain:\n  epochs: 3\n")
    assert _train(cfg, tmp_path) == 1
    assert f"{cfg}:3: duplicate key 'train'" in capsys.readouterr().err
    cfg.write_text("train:\n  epochs: 3\n")
    assert _train(cfg, tmp_path, "data.classes={a: 1, a: 2}") == 1
    assert "duplicate key 'a'" in capsys.readouterr().err
    assert not fake_train


def test_yaml_merge_keys_are_not_duplicates(fake_train, tmp_path):
    cfg = tmp_path / "merge.yaml"
    cfg.write_text("train:\n  <<: {lr: 0.5, epochs: 4}\n  epochs: 2\n")
    assert _train(cfg, tmp_path) == 0
    assert (fake_train[-1].train.lr, fake_train[-1].train.epochs) == (0.5, 2)


def test_non_utf8_config_file(fake_train, tmp_path, capsys):
    cfg = tmp_path / "latin1.yaml"
    cfg.write_bytes("train:\n  epochs: 3\n# r\xe9glage\n".encode("latin-1"))
    assert _train(cfg, tmp_path) == 1
    err = capsys.readouterr().err
    assert f"{cfg}:3: config file is not UTF-8 text" in err and "Traceback" not in err


def test_config_path_is_a_directory(fake_train, tmp_path, capsys):
    assert _train(tmp_path, tmp_path) == 1
    assert f"config file {tmp_path} is a directory" in capsys.readouterr().err


# --------------------------------------------------------------------------- detect inputs


def test_detect_out_is_an_existing_file(toy_checkpoint, toy_builder, tmp_path, capsys):
    np.save(tmp_path / "a.npy", _cloud())
    out = tmp_path / "results.txt"
    out.write_text("keep me")
    assert _detect(toy_checkpoint, tmp_path / "a.npy", out=out) == 2
    err = capsys.readouterr().err
    assert f"--out {out} exists and is not a folder" in err and "Traceback" not in err
    assert out.read_text() == "keep me"
    assert _detect(toy_checkpoint, tmp_path / "a.npy", out=out / "sub") == 1
    err = capsys.readouterr().err
    assert f"parta2 detect: error: {out} is a file, not a folder (needed for {out / 'sub'})" in err


def test_detect_directory_input(toy_checkpoint, toy_builder, tmp_path, capsys):
    src = tmp_path / "clouds"
    src.mkdir()
    np.save(src / "b.npy", _cloud(seed=1))
    _cloud(seed=2).tofile(src / "a.bin")
    (src / "README.txt").write_text("not a cloud")
    out = tmp_path / "out"
    assert _detect(toy_checkpoint, src, out=out) == 0
    printed = capsys.readouterr().out
    assert printed.index("a.bin") < printed.index("b.npy")  # sorted
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]
    assert json.loads((out / "b.json").read_text())["source"] == str(src / "b.npy")
    empty = tmp_path / "nothing"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    assert _detect(toy_checkpoint, empty, out=out) == 1
    err = capsys.readouterr().err
    assert f"{empty}: folder holds no point-cloud files (.bin, .npy, .pcd, .las, .laz)" in err


def test_detect_refuses_colliding_outputs(toy_checkpoint, toy_builder, tmp_path, capsys):
    np.save(tmp_path / "a.npy", _cloud())
    assert _detect(toy_checkpoint, tmp_path / "a.npy", tmp_path / "a.npy", out=tmp_path / "o") == 2
    assert "would both write" in capsys.readouterr().err


@pytest.mark.parametrize("arr, words", [
    (_cloud().astype(np.complex64), "got complex values"),
    (np.ones((5, 4), bool), "got boolean values"),
    (np.zeros(8, np.float32), "got shape (8,)"),
    (np.zeros((5, 2), np.float32), "got shape (5, 2)"),
    (np.zeros((2, 5, 4), np.float32), "got shape (2, 5, 4)"),
])
def test_detect_refuses_what_is_not_a_point_array(toy_checkpoint, toy_builder, tmp_path, capsys,
                                                  arr, words):
    np.save(tmp_path / "p.npy", arr)
    assert _detect(toy_checkpoint, tmp_path / "p.npy", out=tmp_path / "o") == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "p.npy") in err and words in err and "Traceback" not in err


@pytest.mark.parametrize("case, words", [
    ("empty", "0 detections: the file holds no points"),
    ("all_nan", "0 detections: every point has NaN/inf coordinates"),
    ("outside", "0 detections: none of the 64 points is inside the model's point_cloud_range"),
])
def test_detect_says_why_there_are_no_detections(toy_checkpoint, toy_builder, tmp_path, capsys,
                                                  case, words):
    pts = _cloud()
    if case == "empty":
        pts = pts[:0]
    elif case == "all_nan":
        pts[:, 0] = np.nan
    else:
        pts[:, 0] -= 100.0  # behind the sensor: x < 0
    path = tmp_path / f"{case}.npy"
    np.save(path, pts)
    assert _detect(toy_checkpoint, path, out=tmp_path / "o") == 0
    cap = capsys.readouterr()
    assert f"parta2 detect: warning: {path}: {words}" in cap.err
    assert f"{path}: 0 detections ->" in cap.out


def test_detect_warns_about_dropped_points(toy_checkpoint, toy_builder, tmp_path, capsys):
    pts = _cloud()
    pts[[3, 7], 1] = np.inf
    pts[10, 2] = np.nan
    np.save(tmp_path / "p.npy", pts)
    assert _detect(toy_checkpoint, tmp_path / "p.npy", out=tmp_path / "o") == 0
    err = capsys.readouterr().err
    assert f"parta2 detect: warning: {tmp_path / 'p.npy'}: dropped 3 points" in err
    assert "0 detections" not in err


def test_detector_api_warnings(toy_checkpoint):
    from parta2.engine.inference import Detector, DetectWarning
    from parta2.errors import DataFormatError

    det = Detector.from_checkpoint(toy_checkpoint, device="cpu",
                                   build_model=lambda cfg: ToyModel())
    pts = _cloud()
    pts[:5, 3] = np.nan
    with pytest.warns(DetectWarning, match="dropped 5 of 64 points with NaN/inf"):
        assert len(det.detect(pts, frame_id="f1")) >= 1
    with pytest.warns(DetectWarning, match="f2: 0 detections: all 64 points have NaN/inf"):
        det.detect(np.full((64, 4), np.nan, np.float32), frame_id="f2")
    with pytest.warns(DetectWarning, match="0 detections: the point cloud is empty"):
        det.detect(np.zeros((0, 4), np.float32))
    with pytest.raises(DataFormatError, match="complex"):
        det.detect(_cloud().astype(np.complex128))
    with pytest.raises(DataFormatError, match=r"got shape \(64, 2\)"):
        det.prepare(_cloud()[:, :2])


def test_detect_missing_calib_and_corrupt_checkpoint(toy_checkpoint, toy_builder, tmp_path,
                                                     capsys):
    np.save(tmp_path / "p.npy", _cloud())
    calib = tmp_path / "calib" / "000000.txt"
    assert _detect(toy_checkpoint, tmp_path / "p.npy", out=tmp_path / "o",
                   extra=["--calib", str(calib)]) == 1
    assert f"calibration file not found: {calib}" in capsys.readouterr().err
    for name, data in (("garbage.pt", b"not a checkpoint at all"), ("empty.pt", b""),
                       ("half.pt", toy_checkpoint.read_bytes()[:4096])):
        (tmp_path / name).write_bytes(data)
        assert _detect(tmp_path / name, tmp_path / "p.npy", out=tmp_path / "o") == 1
        err = capsys.readouterr().err
        assert f"{tmp_path / name}: not a readable parta2 checkpoint" in err, err
        assert "weights_only" not in err and "Traceback" not in err
    (tmp_path / "x.ply").write_text("ply")
    assert _detect(toy_checkpoint, tmp_path / "x.ply", out=tmp_path / "o") == 1
    assert "unsupported point-cloud format '.ply'" in capsys.readouterr().err


def test_detect_says_when_the_camera_fov_crop_left_nothing(toy_checkpoint, toy_builder,
                                                           tmp_path, capsys):
    from parta2.data.kitti.calibration import write_calib
    from parta2.data.synthetic.calib import kitti_calibration

    calib = tmp_path / "calib.txt"
    write_calib(calib, kitti_calibration())
    pts = _cloud()
    pts[:, 0], pts[:, 1] = pts[:, 0] / 6.0, 30.0  # in range, far to the left: not in the image
    np.save(tmp_path / "side.npy", pts)
    out = tmp_path / "o"
    assert main(["detect", "--checkpoint", str(toy_checkpoint), str(tmp_path / "side.npy"),
                 "--out", str(out), "--calib", str(calib), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "0 detections: none of the 64 points is inside the camera's field of view" in err
    assert (out / "side.txt").read_text() == ""
