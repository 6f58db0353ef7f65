"""``parta2 convert-labels``: KITTI label_2 (+ calib) <-> camera-free labels, both ways."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.cli import main
from parta2.data.custom import read_lidar_label, write_lidar_label
from parta2.data.kitti import read_calib, read_label


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from parta2.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, frames=3, seed=4, progress=False)
    return root


def test_kitti_to_custom_to_kitti_keeps_the_3d_fields(synth, tmp_path, capsys):
    labels, calib = synth / "training" / "label_2", synth / "training" / "calib"
    lidar, back = tmp_path / "labels", tmp_path / "label_2"
    assert main(["convert-labels", "--to", "custom", "--labels", str(labels), "--calib",
                 str(calib), "--out", str(lidar)]) == 0
    assert "converted 3 label files" in capsys.readouterr().out
    assert main(["convert-labels", "--to", "kitti", "--labels", str(lidar), "--calib",
                 str(calib), "--out", str(back)]) == 0
    for path in sorted(labels.glob("*.txt")):
        orig = [o for o in read_label(path) if o.type != "DontCare"]
        got = read_label(back / path.name)
        assert [o.type for o in got] == [o.type for o in orig] and orig
        for a, b in zip(orig, got, strict=True):
            np.testing.assert_allclose(b.location, a.location, atol=2e-4)
            np.testing.assert_allclose(b.dimensions, a.dimensions, atol=2e-4)
            assert abs(np.angle(np.exp(1j * (b.rotation_y - a.rotation_y)))) < 2e-4
            assert abs(np.angle(np.exp(1j * (b.alpha - a.alpha)))) < 2e-3
            # the synthetic 2D boxes are the projected 3D boxes: they come back too
            np.testing.assert_allclose(b.bbox, a.bbox, atol=0.05)
        # and the LiDAR boxes are those the dataset makes of the KITTI labels
        from parta2.data.kitti.frame import objects_to_lidar_boxes

        expected = objects_to_lidar_boxes(orig, read_calib(calib / path.name))
        np.testing.assert_allclose(read_lidar_label(lidar / path.name).boxes, expected, atol=1e-5)


def test_custom_to_kitti_to_custom_keeps_the_boxes_and_scores(synth, tmp_path):
    calib = synth / "training" / "calib"
    rng = np.random.default_rng(0)
    src = tmp_path / "results"
    boxes = {}
    for i in range(3):
        b = np.column_stack([rng.uniform(5, 40, 4), rng.uniform(-10, 10, 4), rng.uniform(-1, 0, 4),
                             rng.uniform(3, 5, 4), rng.uniform(1.5, 2, 4), rng.uniform(1.4, 1.8, 4),
                             rng.uniform(-np.pi, np.pi, 4)])
        boxes[i] = b
        write_lidar_label(src / f"{i:06d}.txt", b, ["Car", "Van", "Car", "Truck"], rng.random(4))
    kitti, again = tmp_path / "kitti", tmp_path / "again"
    assert main(["convert-labels", "--to", "kitti", "--labels", str(src), "--calib", str(calib),
                 "--out", str(kitti)]) == 0
    assert len(read_label(kitti / "000000.txt", with_score=True)) == 4  # 16 fields, scored
    assert main(["convert-labels", "--to", "custom", "--labels", str(kitti), "--calib",
                 str(calib), "--out", str(again)]) == 0
    for i in range(3):
        orig, got = read_lidar_label(src / f"{i:06d}.txt", True), read_lidar_label(
            again / f"{i:06d}.txt", True)
        np.testing.assert_allclose(got.boxes[:, :6], orig.boxes[:, :6], atol=2e-4)
        d = np.angle(np.exp(1j * (got.boxes[:, 6] - orig.boxes[:, 6])))
        assert np.abs(d).max() < 2e-4
        np.testing.assert_allclose(got.scores, orig.scores, atol=1e-4)
        assert list(got.names) == list(orig.names)


def test_a_frame_without_calibration_is_named(synth, tmp_path, capsys):
    src = tmp_path / "labels"
    write_lidar_label(src / "999999.txt", np.array([[10, 0, -1, 4, 1.6, 1.5, 0.0]]), ["Car"])
    rc = main(["convert-labels", "--to", "kitti", "--labels", str(src), "--calib",
               str(synth / "training" / "calib"), "--out", str(tmp_path / "o")])
    assert rc == 1 and "999999.txt" in capsys.readouterr().err
