"""parta2.data.pipeline: FOV / range crop and collation into a Batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from parta2.data.config import DataConfig
from parta2.data.kitti import Calibration
from parta2.data.pipeline import (
    box_owner,
    boxes_in_range_mask,
    collate,
    crop_frame,
    fov_mask,
    range_mask,
    voxelize_frame,
)
from parta2.ops import voxel_centers, voxelize
from parta2.structures import Batch, Frame


def random_frame(seed: int, n: int = 3000, m: int = 3, frame_id: str = "x") -> Frame:
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(-5, 75, n), rng.uniform(-45, 45, n), rng.uniform(-3.5, 1.5, n),
                    rng.random(n)], 1).astype(np.float32)
    boxes = np.stack([rng.uniform(5, 60, m), rng.uniform(-30, 30, m), np.full(m, -1.0),
                      np.full(m, 3.9), np.full(m, 1.6), np.full(m, 1.5),
                      rng.uniform(-3, 3, m)], 1).astype(np.float32)
    labels = rng.integers(1, 4, m)
    names = np.array(["Car", "Pedestrian", "Cyclist"])[labels - 1]
    return Frame(frame_id, pts, gt_boxes=boxes, gt_names=names, gt_labels=labels,
                 difficulty=np.zeros(m, np.int64), occlusion=np.zeros(m, np.int64),
                 truncation=np.zeros(m, np.float32), num_points_in_gt=np.full(m, -1))


def test_fov_mask_matches_projection():
    calib = Calibration.typical()
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-20, 60, 2000), rng.uniform(-60, 60, 2000),
                    rng.uniform(-3, 2, 2000)], 1)
    mask = fov_mask(pts, calib, (375, 1242))
    for p, m in zip(pts[:300], mask[:300]):
        rect = calib.lidar_to_rect(p[None])[0]
        uvw = calib.P2 @ np.append(rect, 1.0)
        u, v = uvw[:2] / uvw[2]
        want = (rect[2] > 0) and 0 <= u < 1242 and 0 <= v < 375
        assert m == want
    assert not mask[pts[:, 0] < 0].any()  # behind the sensor: never in the camera FOV
    assert 0 < mask.sum() < len(pts)
    assert fov_mask(np.zeros((0, 4)), calib, (375, 1242)).shape == (0,)


def test_range_mask_agrees_with_voxelizer():
    cfg = DataConfig()
    frame = random_frame(1)
    keep = range_mask(frame.points, cfg.point_cloud_range)
    vox = voxelize(torch.from_numpy(frame.points), cfg.voxel_size, cfg.point_cloud_range,
                   max_points_per_voxel=100, max_voxels=10**6)
    assert int(vox.num_points.sum()) == int(keep.sum())


def test_crop_frame_boxes_only_in_training():
    cfg = DataConfig()
    frame = random_frame(2)
    frame.gt_boxes[0, 0] = 80.0  # centre beyond x1 = 70.4
    train = crop_frame(frame, cfg, training=True)
    test = crop_frame(frame, cfg, training=False)
    assert len(train.gt_boxes) == 2 and len(test.gt_boxes) == 3
    assert range_mask(train.points, cfg.point_cloud_range).all()
    assert boxes_in_range_mask(train.gt_boxes, cfg.point_cloud_range).all()
    assert train.gt_labels.tolist() == frame.gt_labels[1:].tolist()


def test_collate_layout():
    cfg = DataConfig()
    frames = [crop_frame(random_frame(s, m=m), cfg, False) for s, m in ((3, 2), (4, 0), (5, 4))]
    batch = collate([frames[0], None, frames[1], frames[2]], cfg, training=False)
    assert isinstance(batch, Batch) and batch.batch_size == 3
    assert batch.spatial_shape == (40, 1600, 1408)
    assert batch.voxel_coords.dtype == torch.int64 and batch.voxel_coords.shape[1] == 4
    assert batch.voxel_features.dtype == torch.float32 and batch.voxel_features.shape[1] == 4
    assert batch.gt_boxes.shape == (3, 4, 7) and batch.gt_labels.shape == (3, 4)
    assert batch.gt_labels[1].tolist() == [0, 0, 0, 0]
    assert batch.gt_labels[0, 2:].tolist() == [0, 0] and (batch.gt_boxes[0, 2:] == 0).all()
    np.testing.assert_array_equal(batch.gt_boxes[2].numpy(), frames[2].gt_boxes)
    assert batch.frame_ids == ["x", "x", "x"] and len(batch.frames) == 3
    for b, frame in enumerate(frames):
        sel = batch.voxel_coords[:, 0] == b
        vox = voxelize_frame(frame.points, cfg, False)
        assert torch.equal(batch.voxel_coords[sel, 1:], vox.coords)
        assert torch.equal(batch.voxel_features[sel], vox.features)
        assert torch.equal(batch.voxel_num_points[sel], vox.num_points)
    centres = batch.voxel_centers
    assert centres.shape == (len(batch.voxel_coords), 3)
    torch.testing.assert_close(centres, voxel_centers(batch.voxel_coords, cfg.voxel_size,
                                                      cfg.point_cloud_range))
    # the centre of a voxel lies in that voxel
    vs = torch.tensor(cfg.voxel_size)
    lo = torch.tensor(cfg.point_cloud_range[:3])
    idx = torch.floor((centres - lo) / vs).long().flip(1)
    assert torch.equal(idx, batch.voxel_coords[:, 1:])
    # frames with no GT at all: padded to one slot
    empty = collate([frames[1]], cfg, training=False)
    assert empty.gt_boxes.shape == (1, 1, 7) and empty.gt_labels.tolist() == [[0]]
    with pytest.raises(ValueError):
        collate([None], cfg, training=False)


def test_training_voxel_cap_and_generator():
    cfg = DataConfig(max_voxels_train=500, max_voxels_test=800)
    frames = [crop_frame(random_frame(s), cfg, True) for s in (6, 7)]
    a = collate(frames, cfg, True, torch.Generator().manual_seed(0))
    b = collate(frames, cfg, True, torch.Generator().manual_seed(0))
    c = collate(frames, cfg, True, torch.Generator().manual_seed(1))
    counts = torch.bincount(a.voxel_coords[:, 0])
    assert counts.tolist() == [500, 500]
    assert torch.equal(a.voxel_coords, b.voxel_coords)
    assert torch.equal(a.voxel_features, b.voxel_features)
    assert not torch.equal(a.voxel_coords, c.voxel_coords)
    assert a.frames == []  # training batches do not carry the frames
    test = collate(frames, cfg, False)
    assert torch.bincount(test.voxel_coords[:, 0]).tolist() == [800, 800]
    assert (a.voxel_num_points <= cfg.max_points_per_voxel).all()


def test_box_owner_equals_points_in_boxes():
    from parta2.geometry import points_in_boxes

    for seed in range(4):
        frame = random_frame(seed, n=20000, m=12)
        rng = np.random.default_rng(seed)
        # points on box faces and corners too
        b = frame.gt_boxes
        local = rng.choice([-0.5, 0.5], size=(600, 3)) * b[rng.integers(0, len(b), 600), 3:6]
        pts = np.concatenate([frame.points[:, :3], local + b[rng.integers(0, len(b), 600), :3]])
        pts = np.concatenate([pts, np.zeros((len(pts), 1))], 1).astype(np.float32)
        want = points_in_boxes(torch.from_numpy(pts), torch.from_numpy(b)).numpy()
        np.testing.assert_array_equal(box_owner(pts, b), want)
    assert box_owner(np.zeros((0, 4), np.float32), b).shape == (0,)
    assert (box_owner(pts, np.zeros((0, 7), np.float32)) == -1).all()
