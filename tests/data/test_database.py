"""parta2.data.database: build the GT database, sample from it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from parta2.data.config import SamplerConfig
from parta2.data.database import GTSampler, box_frame_to_lidar, build_database, database_paths
from parta2.data.kitti.frame import load_raw_frame
from parta2.errors import DataFormatError
from parta2.geometry import iou_bev, points_in_boxes
from parta2.structures import Frame

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def test_build_writes_index_and_box_frame_points(tiny_root_ro):
    points_path, index_path = database_paths(tiny_root_ro / "gt_database")
    index = json.loads(index_path.read_text())
    objs = index["objects"]
    # tiny: 5 cars, 2 pedestrians, 2 cyclists (Van, Person_sitting, DontCare not stored)
    assert [o["name"] for o in objs].count("Car") == 5
    assert {o["name"] for o in objs} == set(CLASSES)
    assert index["num_frames"] == 3
    packed = np.fromfile(points_path, dtype="<f4").reshape(-1, 4)
    assert len(packed) == sum(o["num_points"] for o in objs)
    for o in objs:
        local = packed[o["offset"]: o["offset"] + o["num_points"]]
        half = np.array(o["box"][3:6]) / 2 + 1e-4
        assert np.all(np.abs(local[:, :3]) <= half)  # box frame: inside +-size/2
        assert o["difficulty"] in (-1, 0, 1, 2)


def test_database_points_roundtrip_to_the_source_frame(tiny_root_ro):
    sampler = GTSampler.from_root(tiny_root_ro, SamplerConfig(min_points=0, filter_difficulty=[]),
                                  CLASSES)
    frame, _ = load_raw_frame(tiny_root_ro / "training", "000001", CLASSES, fov_crop=False)
    owner = points_in_boxes(torch.from_numpy(frame.points[:, :3]),
                            torch.from_numpy(frame.gt_boxes)).numpy()
    entries = [i for i in range(len(sampler.names))]
    index = json.loads(database_paths(tiny_root_ro / "gt_database")[1].read_text())["objects"]
    mine = [i for i in entries if index[i]["frame_id"] == "000001"]
    assert len(mine) == 2  # two cars; the Van is not a target
    for k, e in enumerate(mine):
        local = sampler.object_points(e)
        back = box_frame_to_lidar(local, sampler.boxes[e:e + 1], np.zeros(len(local), np.int64))
        want = frame.points[owner == k]
        np.testing.assert_allclose(np.sort(back, axis=0), np.sort(want, axis=0), atol=1e-4)


def _frame_with(root, frame_id="000000"):
    frame, obstacles = load_raw_frame(root / "training", frame_id, CLASSES)
    return frame, obstacles


@pytest.mark.parametrize("seed", range(6))
def test_sampling_never_overlaps_and_pasted_objects_carry_points(crowded_root, seed):
    cfg = SamplerConfig(sample_groups={"Car": 8, "Pedestrian": 6, "Cyclist": 6}, min_points=5)
    sampler = GTSampler.from_root(crowded_root, cfg, CLASSES)
    frame, obstacles = _frame_with(crowded_root, f"{seed:06d}")
    out = sampler.sample(frame, np.random.default_rng(seed), obstacles)
    m0 = len(frame.gt_boxes)
    assert len(out.gt_boxes) > m0  # something was pasted
    boxes = torch.from_numpy(out.gt_boxes)
    iou = iou_bev(boxes, boxes)
    iou.fill_diagonal_(0)
    assert float(iou.max()) == 0.0  # no two boxes overlap in BEV
    # per class at most the target (the frame had fewer than the target of each)
    for name, target in cfg.sample_groups.items():
        assert int(np.sum(out.gt_names == name)) <= target
    # GT arrays stay aligned; labels match names
    assert len(out.gt_labels) == len(out.gt_names) == len(out.difficulty) == len(out.gt_boxes)
    assert [CLASSES[k - 1] for k in out.gt_labels] == list(out.gt_names)
    # each pasted box holds exactly its database points (scene points inside were removed)
    owner = points_in_boxes(torch.from_numpy(out.points[:, :3]), boxes).numpy()
    counts = np.bincount(owner[owner >= 0], minlength=len(boxes))
    np.testing.assert_array_equal(counts[m0:], out.num_points_in_gt[m0:])
    assert np.all(out.num_points_in_gt[m0:] >= cfg.min_points)
    # the frame's own objects keep their points
    before = points_in_boxes(torch.from_numpy(frame.points[:, :3]),
                             torch.from_numpy(frame.gt_boxes)).numpy()
    np.testing.assert_array_equal(
        counts[:m0], np.bincount(before[before >= 0], minlength=m0))
    # reproducible
    again = sampler.sample(frame, np.random.default_rng(seed), obstacles)
    np.testing.assert_array_equal(again.points, out.points)
    np.testing.assert_array_equal(again.gt_boxes, out.gt_boxes)


def test_obstacles_block_pasting(crowded_root):
    sampler = GTSampler.from_root(crowded_root, SamplerConfig(min_points=0), CLASSES)
    empty = Frame("x", np.zeros((0, 4), np.float32))
    wall = np.array([[16.0, 0.0, -1.0, 40.0, 40.0, 3.0, 0.0]], np.float32)  # covers the area
    out = sampler.sample(empty, np.random.default_rng(0), obstacles=wall)
    assert len(out.gt_boxes) == 0
    out = sampler.sample(empty, np.random.default_rng(0))
    assert len(out.gt_boxes) > 0


def test_target_counts_and_filters(crowded_root):
    frame, obstacles = _frame_with(crowded_root)
    n_car = int(np.sum(frame.gt_names == "Car"))
    cfg = SamplerConfig(sample_groups={"Car": n_car, "Pedestrian": 0, "Cyclist": 0})
    out = GTSampler.from_root(crowded_root, cfg, CLASSES).sample(frame, np.random.default_rng(0))
    assert len(out.gt_boxes) == len(frame.gt_boxes)  # already at the target: nothing pasted
    cfg = SamplerConfig(min_points=10_000)
    sampler = GTSampler.from_root(crowded_root, cfg, CLASSES)
    assert sampler.pool_sizes() == {"Car": 0, "Pedestrian": 0, "Cyclist": 0}
    # a class that is not a target is never pasted
    sampler = GTSampler.from_root(crowded_root, SamplerConfig(), ["Car"])
    assert set(sampler.pool_sizes()) == {"Car"}


def test_scene_ground_placement(crowded_root):
    cfg = SamplerConfig(ground="scene", min_points=0)
    sampler = GTSampler.from_root(crowded_root, cfg, CLASSES)
    sampler.boxes = sampler.boxes.copy()
    sampler.boxes[:, 2] += 0.8  # database boxes float 0.8 m above the ground
    frame, obstacles = _frame_with(crowded_root)
    gx, gy = np.meshgrid(np.arange(2, 40, 0.4), np.arange(-20, 20, 0.4))  # dense ground
    ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.7), np.zeros(gx.size)], 1)
    frame = dataclasses.replace(frame, points=np.concatenate([frame.points, ground]).astype(
        np.float32))
    out = sampler.sample(frame, np.random.default_rng(0), obstacles)
    m0 = len(frame.gt_boxes)
    assert len(out.gt_boxes) > m0
    bottom = out.gt_boxes[m0:, 2] - out.gt_boxes[m0:, 5] / 2
    np.testing.assert_allclose(bottom, -1.7, atol=0.05)  # the fixture's ground plane
    sampler = GTSampler.from_root(crowded_root, dataclasses.replace(cfg, ground="box"), CLASSES)
    out = sampler.sample(frame, np.random.default_rng(0), obstacles)
    np.testing.assert_allclose(out.gt_boxes[m0:, 2] - out.gt_boxes[m0:, 5] / 2, -1.7, atol=0.01)


def test_missing_database_and_bad_frame(tiny_root):
    with pytest.raises(DataFormatError, match="parta2 prepare"):
        GTSampler.from_root(tiny_root, SamplerConfig(), CLASSES)
    (tiny_root / "training" / "velodyne" / "000001.bin").write_bytes(b"\x00" * 17)
    with pytest.raises(DataFormatError, match="000001"):
        build_database(tiny_root, progress=False)
    with pytest.warns(UserWarning, match="000001"):
        summary = build_database(tiny_root, progress=False, skip_bad_frames=True)
    assert "1 bad frames skipped" in summary and "Car 3" in summary


def test_points_inside_two_overlapping_labels_go_to_both(tmp_path, dataset_writer):
    """As OpenPCDet's database: each object keeps every point inside its box, also the
    points it shares with an overlapping label (a pedestrian beside a cyclist)."""
    from parta2.data.kitti import read_velodyne

    boxes = [[10.0, 0.0, -0.83, 0.8, 0.6, 1.73, 0.3],  # pedestrian
             [10.0, 0.3, -0.83, 1.76, 0.6, 1.73, -0.2]]  # cyclist 0.3 m beside: overlapping
    root = dataset_writer(tmp_path / "overlap", {"000000": (boxes, ["Pedestrian", "Cyclist"])})
    build_database(root, progress=False)
    index = json.loads(database_paths(root / "gt_database")[1].read_text())["objects"]
    pts = torch.from_numpy(read_velodyne(root / "training" / "velodyne" / "000000.bin")[:, :3])
    each = [points_in_boxes(pts.double(), torch.tensor([b], dtype=torch.float64)) >= 0
            for b in boxes]
    assert int((each[0] & each[1]).sum()) > 0  # some points are in both
    assert [o["num_points"] for o in index] == [int(m.sum()) for m in each]
