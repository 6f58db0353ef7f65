"""parta2.data.dataset: KittiDataset and make_dataloader."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from parta2.data.config import DataConfig, SamplerConfig
from parta2.data.dataset import KittiDataset, make_dataloader
from parta2.data.kitti.frame import kitti_difficulty
from parta2.data.pipeline import box_owner
from parta2.errors import DataFormatError
from parta2.geometry import iou_bev, points_in_boxes

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def camera_frame_counts(points: np.ndarray, objects, calib) -> np.ndarray:
    """Points inside each KITTI label box, tested in the rect camera frame (independent of
    the camera -> LiDAR box conversion): bottom-centre ``location``, y down, yaw about y."""
    rect = calib.lidar_to_rect(points[:, :3].astype(np.float64))
    counts = []
    for o in objects:
        h, w, l = o.dimensions
        d = rect - o.location
        c, s = np.cos(o.rotation_y), np.sin(o.rotation_y)
        lx = c * d[:, 0] - s * d[:, 2]  # R_y(ry)^T (p - loc)
        lz = s * d[:, 0] + c * d[:, 2]
        eps = 1e-5
        inside = ((np.abs(lx) <= l / 2 + eps) & (np.abs(lz) <= w / 2 + eps)
                  & (d[:, 1] <= eps) & (d[:, 1] >= -h - eps))
        counts.append(int(inside.sum()))
    return np.array(counts, np.int64)


@pytest.mark.parametrize("split", ["train", "val"])
def test_synthetic_boxes_hold_their_objects_points(synth_root, split):
    """Every point the simulator put on a labelled object lies in the dataset's LiDAR box
    of that object (label file -> camera -> LiDAR conversion), and nothing but that object
    and the ground does."""
    from parta2.data.synthetic import simulate_frame

    cfg = DataConfig(fov_crop=False)
    ds = KittiDataset(synth_root, split, CLASSES, cfg, training=False)
    checked = 0
    for i in range(len(ds)):
        frame = ds.load_frame(i)
        sim = simulate_frame(0, int(frame.frame_id))  # generate_dataset(seed=0) frame index
        np.testing.assert_array_equal(frame.points, sim.points)
        targets = [k for k, o in enumerate(sim.labelled) if o.type in CLASSES]
        assert [sim.objects[k].type for k in targets] == list(frame.gt_names)
        owner = box_owner(frame.points, frame.gt_boxes)
        for m, k in enumerate(targets):
            on_object = sim.point_owner == sim.scene_index[k]
            assert on_object.sum() == sim.num_points[k]
            # the simulator's own object points: inside (1 in 1000 may graze a face)
            assert (owner[on_object] == m).sum() >= np.floor(0.999 * sim.num_points[k])
            intruders = (owner == m) & ~on_object & (sim.point_owner != -1)
            assert intruders.sum() <= 0.01 * max(sim.num_points[k], 100)
            checked += int(sim.num_points[k] > 0)
        # the same boxes tested in the camera frame (KITTI's own convention) agree closely
        # (ground returns left out: the label file's 1 cm rounding moves a box's bottom face
        # by up to 5 mm, and ground points within that band may flip)
        lifted = sim.point_owner != -1
        want = camera_frame_counts(frame.points[lifted], [sim.objects[k] for k in targets],
                                   frame.calib)
        got_lifted = np.bincount(owner[lifted & (owner >= 0)], minlength=len(targets))
        assert np.all(np.abs(got_lifted - want) <= 2 + 0.05 * want)
        got = np.bincount(owner[owner >= 0], minlength=len(targets))
        # and the dataset's sample (FOV + range crop) counts what is left
        sample = ds[i]
        assert np.all(sample.num_points_in_gt <= got)
        assert sample.gt_boxes.dtype == np.float32 and sample.points.dtype == np.float32
        assert sample.calib is not None and sample.annos is not None
    assert checked > 0


def test_targets_annos_and_difficulty(tiny_root_ro):
    cfg = DataConfig(sampler=SamplerConfig(enabled=False))
    ds = KittiDataset(tiny_root_ro, "train", None, cfg, training=False)
    f1, f2 = ds[1], ds[2]
    # Van and Person_sitting: not targets (dropped like OpenPCDet), still in annos
    assert list(f1.gt_names) == ["Car", "Car"] and f1.gt_labels.tolist() == [1, 1]
    assert [o.type for o in f1.annos] == ["Car", "Van", "Car", "DontCare"]
    assert list(f2.gt_names) == ["Pedestrian", "Cyclist", "Car"]
    assert f2.gt_labels.tolist() == [2, 3, 1]
    assert len(f2.difficulty) == len(f2.occlusion) == len(f2.truncation) == 3
    assert (f1.num_points_in_gt > 0).all()
    assert kitti_difficulty(np.array([50.0, 30.0, 30.0, 20.0]), np.array([0, 0, 2, 0]),
                            np.array([0.0, 0.2, 0.4, 0.0])).tolist() == [0, 1, 2, -1]
    # the box of the first car at LiDAR (12, 2) with its bottom on the ground (z = -1.7)
    np.testing.assert_allclose(ds[0].gt_boxes[0], [12, 2, -0.92, 3.9, 1.6, 1.56, 0], atol=1e-4)


def test_training_is_reproducible_and_consistent(tiny_root_ro):
    cfg = DataConfig(seed=3)
    ds = KittiDataset(tiny_root_ro, "train", None, cfg, training=True)
    a, b = ds[0], ds[0]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.gt_boxes, b.gt_boxes)
    ds.set_epoch(1)
    c = ds[0]
    assert not np.array_equal(a.gt_boxes[:, :2], c.gt_boxes[:, :2])
    other = KittiDataset(tiny_root_ro, "train", None, dataclasses.replace(cfg, seed=4), True)
    assert not np.array_equal(other[0].gt_boxes[:, :2], a.gt_boxes[:, :2])
    for frame in (a, c):
        boxes = torch.from_numpy(frame.gt_boxes)
        iou = iou_bev(boxes, boxes).fill_diagonal_(0)
        assert float(iou.max()) == 0.0
        owner = points_in_boxes(torch.from_numpy(frame.points[:, :3]), boxes).numpy()
        np.testing.assert_array_equal(np.bincount(owner[owner >= 0], minlength=len(boxes)),
                                      frame.num_points_in_gt)
        assert len(frame.gt_boxes) > 4  # GT sampling pasted objects
        assert len(frame.gt_labels) == len(frame.gt_boxes) == len(frame.gt_names)


def _batches(loader):
    return [(b.voxel_coords.clone(), b.voxel_features.clone(), b.gt_boxes.clone(), b.frame_ids)
            for b in loader]


def test_dataloader_identical_for_identical_seeds(tiny_root_ro):
    cfg = DataConfig(seed=0, max_voxels_train=1500)
    ds = KittiDataset(tiny_root_ro, "train", None, cfg, training=True)
    serial = make_dataloader(ds, cfg, 2, True, num_workers=0, seed=5)
    parallel = make_dataloader(ds, cfg, 2, True, num_workers=2, seed=5)  # persistent workers
    runs = {}
    for epoch in (0, 1):
        ds.set_epoch(epoch)  # reaches the persistent workers through shared memory
        runs[epoch] = [_batches(serial), _batches(parallel)]
    ds.set_epoch(0)
    runs[0].append(_batches(make_dataloader(ds, cfg, 2, True, 0, seed=5)))  # a fresh loader
    for epoch in (0, 1):
        first = runs[epoch][0]
        assert all(len(b[0]) <= 2 * 1500 for b in first)
        for other in runs[epoch][1:]:
            assert len(other) == len(first)
            for x, y in zip(first, other):
                assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])
                assert torch.equal(x[2], y[2]) and x[3] == y[3]
    # epoch 1 draws new augmentations (compare batches holding the same frames)
    epoch0 = {tuple(b[3]): b for b in runs[0][0]}
    moved = [not torch.equal(b[0], epoch0[tuple(b[3])][0]) for b in runs[1][0]
             if tuple(b[3]) in epoch0]
    assert all(moved)


# --------------------------------------------------------------------------- bad data


def corrupt_bin(root):
    (root / "training" / "velodyne" / "000001.bin").write_bytes(b"\x00" * 30)


def bad_label(root):
    (root / "training" / "label_2" / "000001.txt").write_text("Car 0 0 oops\n")


def nan_points(root):
    p = root / "training" / "velodyne" / "000001.bin"
    pts = np.fromfile(p, dtype="<f4").reshape(-1, 4)
    pts[5, 1] = np.nan
    pts.tofile(p)


def zero_box(root):
    p = root / "training" / "label_2" / "000001.txt"
    lines = p.read_text().splitlines()
    tok = lines[0].split()
    tok[8:11] = ["0", "1.6", "3.9"]  # h = 0
    p.write_text("\n".join([" ".join(tok), *lines[1:]]) + "\n")


def no_points_in_range(root):
    p = root / "training" / "velodyne" / "000001.bin"
    pts = np.fromfile(p, dtype="<f4").reshape(-1, 4)
    pts[:, 2] = 5.0  # everything above z1 = 1 m
    pts.tofile(p)


@pytest.mark.parametrize("breaker, message", [
    (corrupt_bin, "multiple of 16"), (bad_label, "label_2"), (nan_points, "NaN"),
    (zero_box, "zero/negative size"), (no_points_in_range, "no point inside"),
])
def test_bad_frames_raise_or_skip(tiny_root, breaker, message):
    breaker(tiny_root)
    cfg = DataConfig(sampler=SamplerConfig(enabled=False))
    ds = KittiDataset(tiny_root, "train", None, cfg, training=True)
    with pytest.raises(DataFormatError, match=message) as err:
        ds[1]
    assert "000001" in str(err.value)
    skip = dataclasses.replace(cfg, skip_bad_frames=True)
    ds = KittiDataset(tiny_root, "train", None, skip, training=True)
    with pytest.warns(UserWarning, match="000001"):
        frame = ds[1]
    assert frame.frame_id == "000002"  # training: the next good frame instead
    test = KittiDataset(tiny_root, "train", None, skip, training=False)
    with pytest.warns(UserWarning, match="000001"):
        assert test[1] is None
    assert test[1] is None  # known bad: skipped without a second warning
    test = KittiDataset(tiny_root, "train", None, skip, training=False)
    loader = make_dataloader(test, skip, batch_size=1, shuffle=False)
    with pytest.warns(UserWarning, match="000001"):
        batches = list(loader)
    assert [b is None for b in batches] == [False, True, False]


def test_synthetic_training_batch(synth_root):
    cfg = DataConfig()
    ds = KittiDataset(synth_root, "train", None, cfg, training=True)
    assert sum(ds.sampler.pool_sizes().values()) > 0
    batches = list(make_dataloader(ds, cfg, batch_size=2, shuffle=True, seed=0))
    again = list(make_dataloader(ds, cfg, batch_size=2, shuffle=True, seed=0))
    for a, b in zip(batches, again):
        assert torch.equal(a.voxel_coords, b.voxel_coords)
        assert torch.equal(a.voxel_features, b.voxel_features)
        assert torch.equal(a.gt_boxes, b.gt_boxes)
    for batch in batches:
        assert (torch.bincount(batch.voxel_coords[:, 0]) <= cfg.max_voxels_train).all()
        for bi in range(batch.batch_size):
            valid = batch.gt_labels[bi] > 0
            boxes = batch.gt_boxes[bi][valid]
            iou = iou_bev(boxes, boxes).fill_diagonal_(0)
            assert float(iou.max()) == 0.0


def test_test_split_without_labels(tiny_root):
    import shutil

    for sub in ("velodyne", "calib"):
        shutil.copytree(tiny_root / "training" / sub, tiny_root / "testing" / sub)
    (tiny_root / "ImageSets" / "test.txt").write_text("000000\n000002\n")
    ds = KittiDataset(tiny_root, "test", None, DataConfig(), training=False)
    frame = ds[1]
    assert frame.frame_id == "000002" and frame.annos is None
    assert frame.gt_boxes.shape == (0, 7) and frame.gt_labels.shape == (0,)
    batch = make_dataloader(ds, ds.cfg, 2, shuffle=False).__iter__().__next__()
    assert batch.batch_size == 2 and batch.gt_labels.tolist() == [[0], [0]]
    with pytest.raises(DataFormatError, match="split file not found"):
        KittiDataset(tiny_root, "nope", None, DataConfig())
