"""parta2 detect / Detector: .bin, .npy and .pcd of the same points give identical boxes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from engine_toy import ToyModel, toy_checkpoint_in

import parta2.engine.build as engine_build
from parta2.cli import main
from parta2.data.kitti import read_velodyne
from parta2.data.pointcloud_io import write_pcd
from parta2.engine.inference import Detector, DetectWarning


@pytest.fixture(scope="module")
def toy_checkpoint(tmp_path_factory):
    return toy_checkpoint_in(tmp_path_factory.mktemp("ck"))


@pytest.fixture
def toy_builder(monkeypatch):
    """`parta2 detect` builds the toy model instead of Part-A2 (the checkpoint holds a toy)."""
    monkeypatch.setattr(engine_build, "_build_model", lambda cfg: ToyModel())


@pytest.fixture
def clouds(synth_root, tmp_path):
    from parta2.data.kitti import write_velodyne

    src = sorted((synth_root / "training" / "velodyne").glob("*.bin"))[0]
    pts = read_velodyne(src)[::4]  # a quarter of a synthetic scan keeps the test quick
    files = [tmp_path / "cloud.bin", tmp_path / "cloud.npy", tmp_path / "cloud.pcd",
             tmp_path / "ascii.pcd"]
    write_velodyne(files[0], pts)
    np.save(files[1], pts)
    write_pcd(files[2], pts, "binary")
    write_pcd(files[3], pts, "ascii")
    return files, synth_root / "training" / "calib" / f"{src.stem}.txt"


def test_cli_detect_identical_across_formats(toy_checkpoint, toy_builder, clouds, tmp_path,
                                             capsys):
    files, calib = clouds
    out = tmp_path / "json"
    assert main(["detect", "--checkpoint", str(toy_checkpoint), *map(str, files), "--out",
                 str(out), "--format", "json", "--device", "cpu"]) == 0
    results = [json.loads((out / name).read_text()) for name in
               ("cloud_bin.json", "cloud_npy.json", "cloud_pcd.json", "ascii.json")]
    assert results[0]["boxes"] and results[0]["frame"] == "lidar"
    for r in results[1:]:
        assert r["boxes"] == results[0]["boxes"] and r["scores"] == results[0]["scores"]
    # KITTI labels with a calibration: identical files
    out = tmp_path / "kitti"
    assert main(["detect", "--checkpoint", str(toy_checkpoint), *map(str, files[:3]), "--out",
                 str(out), "--calib", str(calib)]) == 0
    texts = [(out / f"cloud_{e}.txt").read_text() for e in ("bin", "npy", "pcd")]
    assert texts[0].startswith("Car ") and texts[0] == texts[1] == texts[2]
    # KITTI asked for without a calibration: JSON, and it says so
    capsys.readouterr()
    assert main(["detect", "--checkpoint", str(toy_checkpoint), str(files[0]), "--out",
                 str(tmp_path / "nocalib")]) == 0
    assert "no --calib" in capsys.readouterr().out
    assert (tmp_path / "nocalib" / "cloud.json").is_file()


def test_detector_api(toy_checkpoint, clouds):
    from parta2.data.kitti import read_calib

    files, calib_path = clouds
    det = Detector.from_checkpoint(toy_checkpoint, device="cpu",
                                   build_model=lambda cfg: ToyModel())
    pts = read_velodyne(files[0])
    a = det.detect(pts)
    b = det.detect(torch.from_numpy(pts))
    c = det.detect(pts[:, :3])  # no intensity column: zeros
    assert len(a) == 1 and torch.equal(a.boxes, b.boxes)
    assert a.label_names == ["Car"] and c.boxes.shape == (1, 7)
    calib = read_calib(calib_path)
    n_all = len(det.prepare(pts).points)
    n_fov = len(det.prepare(pts, calib=calib).points)
    assert 0 < n_fov < n_all  # the FOV crop applies only with a calibration
    with pytest.warns(DetectWarning, match="0 detections: the point cloud is empty"):
        empty = det.detect(np.zeros((0, 4), np.float32))
    assert len(empty) == 0 and empty.names == det.class_names


def test_detect_errors(toy_checkpoint, toy_builder, tmp_path, capsys):
    rc = main(["detect", "--checkpoint", str(toy_checkpoint), str(tmp_path / "none.bin"),
               "--out", str(tmp_path / "o")])
    assert rc == 1 and "no such point-cloud file" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    (tmp_path / "p.npy").write_bytes(b"")
    np.save(tmp_path / "p.npy", np.zeros((3, 4), np.float32))
    rc = main(["detect", "--checkpoint", str(bad), str(tmp_path / "p.npy"), "--out",
               str(tmp_path / "o")])
    assert rc == 1 and "not a readable parta2 checkpoint" in capsys.readouterr().err


def test_sparse_gemm_flag_reaches_the_model_config(toy_checkpoint, monkeypatch, clouds, tmp_path,
                                                   capsys):
    """``--sparse-gemm`` (detect, evaluate) replaces the checkpoint config's model.sparse_gemm
    before the model is built (the builder then sets every sparse convolution, tested in
    tests/sparse/test_gemm_precision.py); an exported file refuses it."""
    from parta2.cli import SPARSE_GEMM_CHOICES
    from parta2.errors import ConfigError
    from parta2.sparse.backend import GEMM_PRECISIONS

    assert SPARSE_GEMM_CHOICES == GEMM_PRECISIONS

    seen = []
    monkeypatch.setattr(engine_build, "_build_model",
                        lambda cfg: seen.append(cfg.model.sparse_gemm) or ToyModel())
    files, _ = clouds
    assert main(["detect", "--checkpoint", str(toy_checkpoint), str(files[0]), "--out",
                 str(tmp_path / "a"), "--sparse-gemm", "bfloat16"]) == 0
    assert main(["detect", "--checkpoint", str(toy_checkpoint), str(files[0]), "--out",
                 str(tmp_path / "b")]) == 0
    assert seen == ["bfloat16", "float32"]
    with pytest.raises(ConfigError, match="sparse_gemm"):
        engine_build.model_from_checkpoint(toy_checkpoint, "cpu", sparse_gemm="half")
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"")
    assert main(["detect", "--checkpoint", str(onnx), str(files[0]), "--out", str(tmp_path / "c"),
                 "--backend", "onnxruntime", "--sparse-gemm", "auto"]) != 0
    assert "--sparse-gemm applies to checkpoints" in capsys.readouterr().err
