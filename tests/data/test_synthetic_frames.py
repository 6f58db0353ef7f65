"""Random simulated frames: the statistics issue 5 asks for, over a 50-frame set."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from parta2.data.synthetic import difficulty, simulate_frame
from parta2.geometry import (
    boxes_camera_to_lidar,
    boxes_to_corners,
    enlarge_boxes,
    intersection_bev,
    points_in_boxes_mask,
)

FRAMES = 50
SEED = 11


@pytest.fixture(scope="module")
def frames():
    return [simulate_frame(SEED, i) for i in range(FRAMES)]


def _in_view(frame) -> int:
    """Points that project into image_2 (in front of the camera)."""
    front = frame.points[frame.points[:, 0] > 0, :3].astype(np.float64)
    uv, depth = frame.calib.lidar_to_image(front)
    h, w = frame.image_size
    return int(((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
                & (uv[:, 1] < h)).sum())


def test_points_and_labels_per_frame(frames):
    for f in frames:
        assert 100_000 <= len(f.points) <= 130_000
        assert 12_000 <= _in_view(f) <= 30_000  # about 20 000 in the camera view
        assert 5 <= len(f.labelled) <= 25
        assert f.points.dtype == np.float32 and np.isfinite(f.points).all()
    types = {o.type for f in frames for o in f.labelled}
    assert {"Car", "Pedestrian", "Cyclist"} <= types
    assert {"Van", "Truck"} & types  # neighbour / other classes appear too
    cars = [sum(o.type == "Car" for o in f.labelled) for f in frames]
    assert np.mean(cars) >= 6


def test_difficulties_and_occlusion_levels_all_occur(frames):
    labels = [o for f in frames for o in f.labelled]
    for cls in ("Car", "Pedestrian"):
        levels = {difficulty(o) for o in labels if o.type == cls}
        assert {0, 1, 2} <= levels, cls
    assert {0, 1, 2} <= {o.occluded for o in labels}
    assert any(o.truncated > 0.3 for o in labels) and any(o.truncated == 0 for o in labels)
    assert any(o.type == "DontCare" for f in frames for o in f.objects)


def _inside_own_box(points: np.ndarray, owner_box: np.ndarray, boxes: np.ndarray,
                    margin: float) -> np.ndarray:
    """Whether each point (N,3) lies in boxes[owner_box] (N,) grown by ``margin`` per face."""
    b = boxes[owner_box]
    d = points - b[:, :3]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return ((np.abs(lx) <= b[:, 3] / 2 + margin) & (np.abs(ly) <= b[:, 4] / 2 + margin)
            & (np.abs(d[:, 2]) <= b[:, 5] / 2 + margin))


def test_object_points_lie_inside_their_boxes(frames):
    """>= 99 % of each labelled object's points are inside its box enlarged by 1 cm, both the
    exact box and the one read back from the label through the calibration; without the
    1 cm, all of them are."""
    checked = 0
    for f in frames:
        labelled = f.labelled
        cam = torch.tensor([[*o.location, o.dimensions[2], o.dimensions[0], o.dimensions[1],
                             o.rotation_y] for o in labelled], dtype=torch.float64)
        from_label = boxes_camera_to_lidar(cam, f.calib).numpy()
        slot = np.full(len(f.scene.objects), -1)
        slot[f.scene_index] = np.arange(len(labelled))
        k = np.where(f.point_owner >= 0, slot[np.maximum(f.point_owner, 0)], -1)
        on = k >= 0
        counts = np.bincount(k[on], minlength=len(labelled))
        np.testing.assert_array_equal(counts, f.num_points)
        pts = f.points[on, :3].astype(np.float64)
        for boxes in (f.boxes, from_label):
            inside = _inside_own_box(pts, k[on], boxes, 0.01)
            share = np.bincount(k[on], weights=inside, minlength=len(labelled)) / np.maximum(
                counts, 1)
            assert np.all(share[counts > 0] >= 0.99), share
            assert _inside_own_box(pts, k[on], boxes, 1e-5).all()
        checked += int((counts > 0).sum())
    assert checked > 300
    # the reference implementation agrees with parta2.geometry on one frame
    f = frames[0]
    own = f.point_owner == f.scene_index[0]
    pts = torch.as_tensor(f.points[own, :3], dtype=torch.float64)
    mask = points_in_boxes_mask(pts, enlarge_boxes(torch.as_tensor(f.boxes[:1]), 0.02))[0]
    ref = _inside_own_box(pts.numpy(), np.zeros(len(pts), np.int64), f.boxes[:1], 0.01)
    np.testing.assert_array_equal(mask.numpy(), ref)


def test_point_counts_fall_with_range(frames):
    depth, count = [], []
    for f in frames:
        for o, n in zip(f.labelled, f.num_points):
            if o.type == "Car" and o.occluded == 0:
                depth.append(o.location[2])
                count.append(n)
    depth, count = np.array(depth), np.array(count)
    medians = [np.median(count[(depth >= a) & (depth < b)]) for a, b in
               ((0, 15), (15, 30), (30, 45), (45, 70))]
    assert all(a > b for a, b in zip(medians, medians[1:])), medians
    assert medians[0] > 500 and medians[-1] < 100


def test_labelled_objects_do_not_overlap(frames):
    for f in frames:
        b = torch.as_tensor(f.boxes)
        inter = intersection_bev(b, b)
        off = inter[~torch.eye(len(b), dtype=torch.bool)]
        assert float(off.max()) <= 1e-9


def test_labels_agree_with_the_calibration(frames):
    """2D boxes = projected corners clipped to the image; truncation = area outside;
    alpha = ry - atan2(x, z); 2D fields have 2 decimals, 3D fields 4."""
    h, w = frames[0].image_size
    for f in frames:
        labelled = f.labelled
        corners = boxes_to_corners(torch.as_tensor(f.boxes)).numpy()
        rect = f.calib.lidar_to_rect(corners.reshape(-1, 3)).reshape(-1, 8, 3)
        front = (rect[..., 2] > 0.1).all(axis=1)
        box = f.calib.boxes_to_image(rect)
        clip = f.calib.boxes_to_image(rect, image_size=(h, w))
        for k, o in enumerate(labelled):
            for v in (o.truncated, *o.bbox):
                assert v == round(v, 2)
            for v in (o.alpha, *o.dimensions, *o.location, o.rotation_y):
                assert v == round(v, 4)
            assert 0.0 <= o.truncated <= 1.0 and -np.pi <= o.alpha <= np.pi
            assert o.bbox[0] < o.bbox[2] and o.bbox[1] < o.bbox[3]
            if not front[k]:
                assert o.truncated > 0.3
                continue
            np.testing.assert_allclose(o.bbox, clip[k], atol=0.005 + 1e-9)
            area = (clip[k, 2] - clip[k, 0]) * (clip[k, 3] - clip[k, 1])
            full = (box[k, 2] - box[k, 0]) * (box[k, 3] - box[k, 1])
            assert o.truncated == pytest.approx(1 - area / full, abs=0.005 + 1e-9)
            a = o.rotation_y - np.arctan2(o.location[0], o.location[2])
            d = (o.alpha - a + np.pi) % (2 * np.pi) - np.pi
            assert abs(d) <= 2e-4
