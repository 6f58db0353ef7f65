"""Hand-built simulated scenes: occlusion, truncation, 2D boxes, placement without collisions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from parta2.data.synthetic import GroundModel, Scene, difficulty, kitti_calibration, simulate_scene
from parta2.data.synthetic import objects as ob
from parta2.data.synthetic.labels import OCC_LARGELY, OCC_PARTLY
from parta2.geometry import boxes_to_corners


def _car(l=4.0, w=1.7, h=1.5):
    return ob.car(np.random.default_rng(0), size=(l, w, h))


def _label_of(frame, obj):
    index = frame.scene.objects.index(obj)
    k = int(np.nonzero(frame.scene_index == index)[0][0])
    return k, frame.objects[k]


@pytest.fixture(scope="module")
def walled():
    """A 4 m wall 10 m ahead, a car hidden behind it, a car in the open, a car behind a
    low wall (its lower part hidden)."""
    scene = Scene(GroundModel(z0=-1.73))
    wall = scene.add(ob.wall(6.0, 0.3, 4.0, 0.3), 10.0, 0.0, np.pi / 2)
    hidden = scene.add(_car(), 20.0, 0.0, 0.0)
    open_car = scene.add(_car(), 14.0, -6.0, 0.1)
    scene.add(ob.wall(6.0, 0.3, 0.9, 0.3), 14.0, 5.0, np.pi / 2)
    low = scene.add(_car(), 18.0, 6.0, 0.0)
    assert None not in (wall, hidden, open_car, low)
    return simulate_scene(scene, seed=0, min_visible_rays=0), hidden, open_car, low


def test_hidden_box_gets_no_points_and_occlusion_2(walled):
    frame, hidden, open_car, _ = walled
    k, label = _label_of(frame, hidden)
    assert frame.num_points[k] == 0
    assert not (frame.point_owner == frame.scene.objects.index(hidden)).any()
    assert frame.occluded_fraction[k] == 1.0
    assert label.type == "Car" and label.occluded == 2
    k, label = _label_of(frame, open_car)
    assert frame.num_points[k] > 200
    assert frame.occluded_fraction[k] < OCC_PARTLY and label.occluded == 0
    assert label.truncated == 0.0 and difficulty(label) == 0


def test_hidden_box_is_not_labelled_by_default(walled):
    frame, hidden, _, _ = walled
    default = simulate_scene(frame.scene, seed=0)
    hidden_index = frame.scene.objects.index(hidden)
    assert hidden_index not in default.scene_index
    assert len(default.labelled) == len(frame.labelled) - 1


def test_partly_hidden_car_is_partly_occluded(walled):
    frame, _, _, low = walled
    k, label = _label_of(frame, low)
    assert frame.num_points[k] > 20
    assert OCC_PARTLY <= frame.occluded_fraction[k] < 1.0
    expect = 1 if frame.occluded_fraction[k] < OCC_LARGELY else 2
    assert label.occluded == expect
    # its visible points are all seen over the low wall's top (x = 14 m, z = -0.83 m)
    pts = frame.points[frame.point_owner == frame.scene.objects.index(low)]
    assert (pts[:, 2] * 14.0 / pts[:, 0]).min() > -1.73 + 0.9 - 0.03


def test_self_occlusion_only_visible_faces_return():
    """A lone car seen from its rear-left: points on the near faces, none on the far ones."""
    scene = Scene(GroundModel(z0=-1.73))
    car = scene.add(_car(), 10.0, 4.0, 0.0)
    frame = simulate_scene(scene, seed=1)
    k, label = _label_of(frame, car)
    assert label.occluded == 0
    pts = frame.points[frame.point_owner == 0, :3]
    local = pts - frame.boxes[k, :3]  # heading 0: box axes = LiDAR axes
    # between the sill and the bonnet: the roof and bonnet are seen from above, and the
    # far wheels from under the car
    local = local[(local[:, 2] < -0.1) & (local[:, 2] > -0.4)]
    l, w = frame.boxes[k, 3:5]
    assert (local[:, 0] < -l / 2 + 0.15).sum() > 20  # rear face seen
    assert (local[:, 1] < -w / 2 + 0.15).sum() > 20  # right side (facing the sensor) seen
    rear, right = local[:, 0] < -l / 2 + 0.15, local[:, 1] < -w / 2 + 0.15
    assert ((local[:, 1] > w / 2 - 0.15) & ~rear).sum() == 0  # far side hidden
    assert ((local[:, 0] > l / 2 - 0.15) & ~right).sum() == 0  # front face hidden


def _unclipped_boxes(frame, boxes):
    corners = boxes_to_corners(torch.as_tensor(boxes)).numpy()
    rect = frame.calib.lidar_to_rect(corners.reshape(-1, 3)).reshape(-1, 8, 3)
    return rect, frame.calib.boxes_to_image(rect)


def test_truncation_and_2d_box_follow_the_projection():
    scene = Scene(GroundModel(z0=-1.73))
    edge = scene.add(_car(), 9.0, 8.0, 0.3)  # at the left image border
    centre = scene.add(_car(), 25.0, 0.5, 0.0)
    beside = scene.add(_car(), 2.0, 2.6, 0.0)  # half behind the camera
    behind = scene.add(_car(), -10.0, 0.0, 0.0)
    frame = simulate_scene(scene, seed=0)
    calib, (h, w) = kitti_calibration(), frame.image_size
    assert frame.calib == calib
    for obj, truncated in ((edge, True), (centre, False)):
        k, label = _label_of(frame, obj)
        rect, box = _unclipped_boxes(frame, frame.boxes[k : k + 1])
        assert (rect[..., 2] > 0.1).all()
        clipped = box.copy()
        clipped[:, 0::2] = np.clip(clipped[:, 0::2], 0, w - 1)
        clipped[:, 1::2] = np.clip(clipped[:, 1::2], 0, h - 1)
        np.testing.assert_allclose(label.bbox, clipped[0], atol=0.005 + 1e-9)
        area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
        trunc = 1 - area(clipped[0]) / area(box[0])
        assert label.truncated == pytest.approx(trunc, abs=0.005 + 1e-9)
        assert (label.truncated > 0.05) == truncated
        # alpha = ry - atan2(x, z), wrapped
        a = label.rotation_y - np.arctan2(label.location[0], label.location[2])
        a = (a + np.pi) % (2 * np.pi) - np.pi
        assert abs((label.alpha - a + np.pi) % (2 * np.pi) - np.pi) <= 2e-4
    k, label = _label_of(frame, beside)
    assert label.truncated > 0.5 and label.bbox[0] == 0.0
    index = frame.scene.objects.index(behind)
    assert index not in frame.scene_index  # not in the camera's view: no label
    assert (frame.point_owner == index).sum() > 100  # but the 360 degree sweep sees it


def test_far_visible_target_is_dontcare():
    scene = Scene(GroundModel(z0=-1.73))
    scene.add(_car(), 85.0, 1.0, 0.0)
    near = scene.add(ob.pedestrian(np.random.default_rng(1)), 15.0, -2.0, 1.0)
    frame = simulate_scene(scene, seed=0)
    assert [o.type for o in frame.objects] == ["Pedestrian", "DontCare"]
    dc = frame.objects[1]
    assert dc.truncated == -1 and dc.occluded == -1 and dc.alpha == -10
    assert dc.bbox[2] > dc.bbox[0] and dc.bbox[3] > dc.bbox[1]
    assert frame.boxes.shape == (1, 7)
    assert frame.scene_index.tolist() == [frame.scene.objects.index(near)]


def test_placement_rejects_collisions_in_bev_and_height():
    scene = Scene(GroundModel(z0=-1.73))
    assert scene.add(_car(), 10.0, 0.0, 0.0) is not None
    assert scene.add(_car(), 12.0, 0.5, 0.4) is None  # overlaps
    assert scene.add(_car(), 14.3, 0.0, 0.0, clearance=0.2) is not None  # 0.3 m gap
    assert scene.add(_car(), 18.6, 0.0, 0.0, clearance=0.5) is None  # too close for 0.5 m
    rng = np.random.default_rng(0)
    tree = scene.add(ob.tree(rng), 10.0, 8.0, 0.0)
    assert tree is not None
    assert scene.add(ob.pedestrian(rng), 10.0, 8.0, 0.0) is None  # the trunk
    assert scene.add(ob.pedestrian(rng), 10.0, 9.0, 0.0) is not None  # under the crown
    scene.reserve(0.0, 0.0, 5.0, 2.0)
    assert scene.add(_car(), 0.5, 0.0, 0.0) is None


@pytest.mark.parametrize("name", ["Car", "Van", "Truck", "Pedestrian", "Cyclist"])
def test_templates_have_their_class_size(name):
    """Label dimensions follow the class statistics and hold every primitive."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        t = ob.BUILDERS[name](rng)
        (ml, sl, lo_l, hi_l), (mw, sw, lo_w, hi_w), (mh, sh, lo_h, hi_h) = ob.SIZE_STATS[name]
        l, w, h = t.box_size
        tol = 0.02
        assert lo_l - tol <= l <= hi_l + tol and lo_w - tol <= w <= hi_w + tol
        assert lo_h - tol <= h <= hi_h + tol
        lo = t.box_center - t.box_size / 2
        hi = t.box_center + t.box_size / 2
        assert np.all(t.center - t.half >= lo - 1e-9) and np.all(t.center + t.half <= hi + 1e-9)
        assert lo[2] == pytest.approx(-ob.LABEL_MARGIN_BOTTOM)  # resting on the ground
        assert (t.center - t.half)[:, 2].min() == pytest.approx(0.0)
        assert len(t.kind) >= 4  # several primitives
