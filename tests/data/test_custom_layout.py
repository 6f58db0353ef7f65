"""The camera-free layout (``parta2.data.custom``): reading, checks, the dataset and the database."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.data.config import DataConfig, SamplerConfig
from parta2.data.custom import (
    count_points_in_boxes,
    range_band,
    read_lidar_label,
    resolve_format,
    write_lidar_label,
)
from parta2.data.database import build_database
from parta2.data.dataset import KittiDataset
from parta2.data.kitti import write_split
from parta2.errors import ConfigError, DataFormatError


def car(x, y, yaw=0.0):
    return [x, y, -1.7 + 0.78, 3.9, 1.6, 1.56, yaw]


def ped(x, y):
    return [x, y, -1.7 + 0.87, 0.8, 0.6, 1.73, 0.3]


def scene(seed: int, boxes: np.ndarray, per_box: int = 60) -> np.ndarray:
    """(N, 4) points: a ground plane at z = -1.7 and ``per_box`` points inside each box."""
    from parta2.geometry import box_frame_to_points

    rng = np.random.default_rng(seed)
    ground = np.stack([rng.uniform(2, 70, 2000), rng.uniform(-30, 30, 2000),
                       np.full(2000, -1.7)], 1)
    local = (rng.uniform(0.05, 0.95, (len(boxes), per_box, 3)) - 0.5) * boxes[:, None, 3:6]
    obj = box_frame_to_points(local.reshape(-1, 3), boxes, np.repeat(np.arange(len(boxes)), per_box))
    xyz = np.concatenate([ground, obj])
    return np.concatenate([xyz, rng.random((len(xyz), 1))], 1).astype(np.float32)


def _cfg(**kw) -> DataConfig:
    kw.setdefault("sampler", SamplerConfig(enabled=False))
    return DataConfig(fov_crop=False, point_cloud_range=(0, -40, -3, 70.4, 40, 1), **kw)


@pytest.fixture
def custom_root(tmp_path):
    """Two frames: a car and a pedestrian each, plus a Truck (not a target) in frame 0."""
    root = tmp_path / "lidar"
    (root / "points").mkdir(parents=True)
    for i, boxes in enumerate([np.array([car(10, 2, 0.3), ped(20, -3)]),
                               np.array([car(35, -5), ped(8, 1)])]):
        fid = f"{i:06d}"
        np.save(root / "points" / f"{fid}.npy", scene(i, boxes))
        names = ["Car", "Pedestrian"]
        if i == 0:
            boxes = np.concatenate([boxes, [[50.0, 10.0, -0.2, 9.0, 2.5, 3.0, 0.0]]])
            names.append("Truck")
        write_lidar_label(root / "labels" / f"{fid}.txt", boxes, names)
    write_split(root / "ImageSets" / "train.txt", ["000000", "000001"])
    return root


def test_label_file_round_trip_and_line_numbers(tmp_path):
    boxes = np.array([car(10, 2, 0.3), ped(20, -3)])
    path = tmp_path / "a.txt"
    write_lidar_label(path, boxes, ["Car", "Pedestrian"])
    path.write_text("# a comment\n\n" + path.read_text())
    got = read_lidar_label(path)
    np.testing.assert_allclose(got.boxes, boxes, atol=1e-6)
    assert list(got.names) == ["Car", "Pedestrian"] and list(got.lines) == [3, 4]


@pytest.mark.parametrize("line, message", [
    ("1 2 3 4 5 6 Car", "a.txt:2: expected 8 fields"),
    ("1 2 3 4 5 6 7 Car 0.9", "a 9th field"),
    ("1 2 x 4 5 6 7 Car", "a.txt:2: 'x' is not a number"),
    ("1 2 3 4 0 6 7 Car", "a.txt:2: box size"),
    ("1 2 3 4 5 nan 7 Car", "a.txt:2: a NaN/inf value"),
    ("Car 0 0 -1 0 0 10 10 1.5 1.6 3.9 1 1 10 0", "KITTI label_2 line"),
])
def test_malformed_label_lines_name_the_file_and_line(tmp_path, line, message):
    path = tmp_path / "a.txt"
    path.write_text("1 2 3 4 5 6 0.1 Car\n" + line + "\n")
    with pytest.raises(DataFormatError, match=message.replace("(", r"\(")):
        read_lidar_label(path)


def test_format_detection(custom_root, tmp_path):
    assert resolve_format(custom_root) == "custom"
    assert resolve_format(tmp_path / "nothing") == "kitti"
    with pytest.raises(DataFormatError, match="needs a points/ folder"):
        resolve_format(tmp_path / "nothing", "custom")
    with pytest.raises(ConfigError, match="data.format"):
        resolve_format(custom_root, "nuscenes")


def test_range_bands_and_point_counts():
    boxes = np.array([car(10, 2), car(30, 0), car(40, 30), car(-49, 0)])
    assert range_band(boxes).tolist() == [0, 1, 2, 1]
    pts = np.array([[10, 2, -0.9], [10.5, 2.2, -1.0], [30, 0, -0.9], [0, 0, 0]], np.float32)
    assert count_points_in_boxes(pts, boxes).tolist() == [2, 1, 0, 0]


def test_dataset_reads_the_layout_with_targets_and_ignored_classes(custom_root):
    ds = KittiDataset(custom_root, "train", cfg=_cfg(classes=["Car", "Pedestrian"],
                                                     ignore_classes=["Truck"]))
    assert ds.format == "custom" and len(ds) == 2
    frame = ds[0]
    assert frame.calib is None and list(frame.gt_names) == ["Car", "Pedestrian"]
    assert frame.gt_labels.tolist() == [1, 2] and frame.difficulty.tolist() == [0, 0]
    np.testing.assert_allclose(frame.gt_boxes[0], car(10, 2, 0.3), atol=1e-5)
    assert (frame.num_points_in_gt > 0).all()
    annos = frame.annos  # every labelled box of target and ignored classes, points counted
    assert list(annos.names) == ["Car", "Pedestrian", "Truck"] and annos.num_points[0] >= 55
    _, obstacles = ds._load(0)
    assert obstacles.shape == (1, 7)


def test_a_label_class_with_no_size_is_an_error_naming_it(custom_root):
    ds = KittiDataset(custom_root, "train", cfg=_cfg(classes=["Car", "Pedestrian"]))
    with pytest.raises(DataFormatError, match=r"000000.txt:3: class 'Truck' is not in "
                                              r"data.classes \['Car', 'Pedestrian'\]"):
        ds[0]


def test_fov_crop_on_the_camera_free_layout_is_a_config_error(custom_root):
    with pytest.raises(ConfigError, match="fov_crop: false"):
        KittiDataset(custom_root, "train", cfg=DataConfig(ignore_classes=["Truck"]))


def test_ignore_classes_must_not_name_targets():
    with pytest.raises(ValueError, match="ignore_classes names target classes"):
        DataConfig(classes=["Car"], ignore_classes=["Car"])


def test_database_and_training_sampler_on_the_layout(custom_root):
    cfg = _cfg(classes=["Car", "Pedestrian"], ignore_classes=["Truck"])
    summary = build_database(custom_root, "train", ["Car", "Pedestrian"], progress=False, cfg=cfg)
    assert "4 objects (Car 2, Pedestrian 2)" in summary and "custom layout" in summary
    train_cfg = _cfg(classes=["Car", "Pedestrian"], ignore_classes=["Truck"],
                     sampler=SamplerConfig(sample_groups={"Car": 3, "Pedestrian": 0}))
    ds = KittiDataset(custom_root, "train", cfg=train_cfg, training=True)
    frame = ds[0]
    assert (frame.gt_names == "Car").sum() >= 2  # a car pasted from frame 1


def test_evaluate_checks_the_layout_files_before_any_model(custom_root):
    from parta2.engine.evaluate import check_split_inputs
    from parta2.eval.kitti import MissingFilesError

    assert check_split_inputs(custom_root, "train") == ["000000", "000001"]
    (custom_root / "points" / "000001.npy").unlink()
    (custom_root / "labels" / "000000.txt").unlink()
    with pytest.raises(MissingFilesError, match=r"2 of 2 frames lack their files: .*000000.txt"
                                                r".*points/000001.npy"):
        check_split_inputs(custom_root, "train")
