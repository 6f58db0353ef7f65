"""Overlaps of the KITTI metric: 2D, camera-frame BEV / 3D mapping, pair enumeration."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from parta2.data.kitti import KittiObject
from parta2.eval.kitti_overlap import (
    box3d_overlap_aligned,
    camera_to_geometry_boxes,
    image_overlap_aligned,
    pair_overlaps_bev_3d,
    same_frame_pairs,
)
from parta2.geometry import iou_3d_aligned


def _random_camera_boxes(rng, n):
    """(n, 7) x, y, z, h, w, l, ry; pairs close enough to overlap often."""
    x = rng.uniform(-2, 2, n)
    z = rng.uniform(10, 12, n)
    y = rng.uniform(1.4, 1.8, n)
    hwl = rng.uniform([1.0, 0.5, 0.6], [2.0, 2.0, 5.0], (n, 3))
    return np.c_[x, y, z, hwl, rng.uniform(-np.pi, np.pi, n)]


def _shapely_bev(box):
    x, _, z, _, w, l, ry = box
    c, s = math.cos(ry), math.sin(ry)
    return Polygon([(c * cx + s * cz + x, -s * cx + c * cz + z)
                    for cx, cz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2))])


def test_bev_and_3d_match_the_spec_formulas():
    rng = np.random.default_rng(0)
    a, b = _random_camera_boxes(rng, 300), _random_camera_boxes(rng, 300)
    bev = box3d_overlap_aligned(a, b, "bev")
    iou3 = box3d_overlap_aligned(a, b, "3d")
    assert (bev > 0).sum() > 100
    for i in range(300):
        pa, pb = _shapely_bev(a[i]), _shapely_bev(b[i])
        inter = pa.intersection(pb).area
        assert bev[i] == pytest.approx(inter / (pa.area + pb.area - inter), abs=1e-9)
        # camera y points down: the box spans [y - h, y]
        yov = max(0.0, min(a[i, 1], b[i, 1]) - max(a[i, 1] - a[i, 3], b[i, 1] - b[i, 3]))
        va, vb = np.prod(a[i, 3:6]), np.prod(b[i, 3:6])
        assert iou3[i] == pytest.approx(inter * yov / (va + vb - inter * yov), abs=1e-9)
    assert (iou3 <= bev + 1e-12).all()  # the height overlap is at most the smaller height


def test_one_clip_bev_3d_agrees_with_geometry_iou_3d():
    rng = np.random.default_rng(1)
    a, b = _random_camera_boxes(rng, 500), _random_camera_boxes(rng, 500)
    ga, gb = camera_to_geometry_boxes(a), camera_to_geometry_boxes(b)
    idx = np.arange(500)
    bev, iou3 = pair_overlaps_bev_3d(ga, gb, idx, idx)
    expected = iou_3d_aligned(torch.from_numpy(ga), torch.from_numpy(gb)).numpy()
    np.testing.assert_allclose(iou3, expected, atol=1e-13, rtol=0)
    same, same3 = pair_overlaps_bev_3d(ga, ga, idx, idx)
    np.testing.assert_allclose(same, 1.0, atol=1e-14)
    np.testing.assert_allclose(same3, 1.0, atol=1e-14)


def test_degenerate_boxes_overlap_nothing():
    dc = np.array([[-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0]])
    assert box3d_overlap_aligned(dc, dc, "bev")[0] == 0.0
    assert box3d_overlap_aligned(dc, dc, "3d")[0] == 0.0
    flat = np.array([[0.0, 1.5, 10.0, 0.0, 1.6, 4.0, 0.0]])
    assert box3d_overlap_aligned(flat, flat, "3d")[0] == 0.0
    assert box3d_overlap_aligned(flat, flat, "bev")[0] == pytest.approx(1.0)


def test_image_overlap_criteria():
    det = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10], [5, 5, 5, 5]], float)
    other = np.array([[5, 0, 15, 10], [0, 0, 100, 100], [10, 0, 20, 10], [0, 0, 10, 10]], float)
    np.testing.assert_allclose(image_overlap_aligned(det, other), [1 / 3, 0.01, 0.0, 0.0])
    np.testing.assert_allclose(image_overlap_aligned(det, other, 0), [0.5, 1.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        image_overlap_aligned(det, other, 1)


def test_same_frame_pairs():
    gt_frame = np.array([0, 0, 2, 3])
    det_frame = np.array([0, 1, 2, 2, 2])
    pg, pd = same_frame_pairs(gt_frame, det_frame, np.arange(4), np.arange(5))
    assert list(zip(pg, pd)) == [(0, 0), (1, 0), (2, 2), (2, 3), (2, 4)]
    pg, pd = same_frame_pairs(gt_frame, det_frame, np.array([2]), np.array([3, 4]))
    assert list(zip(pg, pd)) == [(2, 3), (2, 4)]
    pg, pd = same_frame_pairs(np.zeros(0, np.int64), det_frame, np.zeros(0, np.int64),
                              np.arange(5))
    assert pg.size == 0


def test_kitti_object_box_order_reaches_the_overlap():
    """KittiObject dimensions are h, w, l; the camera box is x, y, z, h, w, l, ry."""
    from parta2.eval.kitti import _collect

    o = KittiObject("Car", 0, 0, 0, (0, 0, 1, 1), (1.5, 1.6, 4.0), (1.0, 1.7, 20.0), 0.3)
    cam = _collect([[o]]).cam[0]
    np.testing.assert_array_equal(cam, [1.0, 1.7, 20.0, 1.5, 1.6, 4.0, 0.3])
    np.testing.assert_allclose(camera_to_geometry_boxes(cam[None])[0],
                               [1.0, 20.0, 0.75 - 1.7, 4.0, 1.6, 1.5, -0.3])
