"""Stage-I point targets: foreground / ignore band / part locations."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from model_testkit import SCENE_BOXES, SCENE_LABELS, box_surface_points, car

from parta2.geometry import points_in_boxes
from parta2.model.point_head import assign_point_targets


def test_part_targets_in_unit_cube_and_centre(scene_batch):
    b = scene_batch
    t = assign_point_targets(b.voxel_centers, b.voxel_coords[:, 0], b.gt_boxes, b.gt_labels,
                             (0.2, 0.2, 0.2))
    fg = t.foreground
    assert int(fg.sum()) > 100
    assert bool((t.part_targets[fg] >= 0).all()) and bool((t.part_targets[fg] <= 1).all())
    assert bool((t.part_targets[~fg] == 0).all())
    # labels of the foreground points are the labels of their boxes
    inside = points_in_boxes(b.voxel_centers, b.gt_boxes[0][: len(SCENE_LABELS)])
    want = torch.tensor(SCENE_LABELS)[inside.clamp(min=0)]
    assert torch.equal(t.labels[fg], want[fg])
    # box centres themselves have part location (0.5, 0.5, 0.5)
    boxes = torch.tensor(SCENE_BOXES)
    c = assign_point_targets(boxes[:, :3], torch.zeros(len(boxes), dtype=torch.int64), b.gt_boxes,
                             b.gt_labels, (0.2, 0.2, 0.2))
    assert torch.allclose(c.part_targets, torch.full((len(boxes), 3), 0.5), atol=1e-6)
    assert torch.equal(c.gt_boxes, boxes)


@settings(max_examples=25, deadline=None)
@given(heading=st.floats(-math.pi, math.pi), seed=st.integers(0, 1000))
def test_part_targets_of_surface_points(heading, seed):
    import numpy as np

    box = torch.tensor([car(10.0, 1.0, heading)])
    pts = torch.from_numpy(box_surface_points(box[0].numpy(), np.random.default_rng(seed))).float()
    # pull the points slightly inside so that every one is foreground
    pts = box[:, :3] + 0.999 * (pts - box[:, :3])
    t = assign_point_targets(pts, torch.zeros(len(pts), dtype=torch.int64), box[None], torch.ones(1, 1,
                             dtype=torch.int64), (0.2, 0.2, 0.2))
    assert bool(t.foreground.all())
    p = t.part_targets
    assert bool(((p >= 0) & (p <= 1)).all())
    # surface points lie on a face: some coordinate is ~0 or ~1 (top face: z = 1)
    on_face = ((p < 0.002) | (p > 0.998)).any(dim=1)
    assert bool(on_face.all())


def test_ignore_band_and_background():
    box = torch.tensor([[[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]]])
    pts = torch.tensor([
        [10.0, 0.0, -1.0],   # centre: foreground
        [12.05, 0.0, -1.0],  # 0.05 m outside the front face: in the 0.2 m band -> ignored
        [12.2, 0.0, -1.0],   # 0.2 m outside: background
        [10.0, 1.08, -1.0],  # 0.08 m outside the side: ignored
        [30.0, 0.0, -1.0],   # far: background
    ])
    t = assign_point_targets(pts, torch.zeros(5, dtype=torch.int64), box, torch.ones(1, 1, dtype=torch.int64),
                             (0.2, 0.2, 0.2))
    assert t.labels.tolist() == [1, -1, 0, -1, 0]


def test_points_of_other_frames_and_padding_are_background():
    boxes = torch.zeros(2, 2, 7)
    boxes[0, 0] = torch.tensor([5.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0])
    labels = torch.tensor([[1, 0], [0, 0]])
    pts = torch.tensor([[5.0, 0.0, -1.0], [5.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    t = assign_point_targets(pts, torch.tensor([0, 1, 1]), boxes, labels, (0.2, 0.2, 0.2))
    assert t.labels.tolist() == [1, 0, 0]


@settings(max_examples=20, deadline=None)
@given(heading=st.floats(-3.0, 3.0), seed=st.integers(0, 1000))
def test_axis_part_targets_are_the_same_for_a_car_turned_round(heading, seed):
    """``part_frame="axis"``: a GT box and the same box facing the other way give the same
    part targets; the box frame gives them mirrored in x and y."""
    import numpy as np

    box = torch.tensor([car(10.0, 1.0, heading)])
    turned = box.clone()
    turned[0, 6] += math.pi
    pts = torch.from_numpy(box_surface_points(box[0].numpy(), np.random.default_rng(seed))).float()
    pts = box[:, :3] + 0.999 * (pts - box[:, :3])
    idx, one = torch.zeros(len(pts), dtype=torch.int64), torch.ones(1, 1, dtype=torch.int64)

    def parts(b, frame):
        return assign_point_targets(pts, idx, b[None], one, (0.2, 0.2, 0.2), frame).part_targets

    torch.testing.assert_close(parts(box, "axis"), parts(turned, "axis"), atol=1e-5, rtol=0)
    a, t = parts(box, "box"), parts(turned, "box")
    torch.testing.assert_close(a[:, :2], 1 - t[:, :2], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[:, 2], t[:, 2], atol=1e-6, rtol=0)
