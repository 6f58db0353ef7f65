"""limit_period, rotate_points_z, corners, KITTI camera <-> LiDAR conversions, enlarge_boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from parta2.geometry import (
    boxes_camera_to_lidar,
    boxes_lidar_to_camera,
    boxes_to_corners,
    enlarge_boxes,
    limit_period,
    rotate_points_z,
)
from parta2.geometry.boxes import boxes_to_bev_corners
from tests.geometry.conftest import random_boxes


class FakeCalib:
    """KITTI-like calibration: rect = R @ lidar + t with R the LiDAR -> camera axes swap
    (x_cam = -y_lidar, y_cam = -z_lidar, z_cam = x_lidar) slightly rotated."""

    def __init__(self, yaw: float = 0.01, t=(0.02, -0.08, -0.27)):
        swap = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=torch.float64)
        c, s = math.cos(yaw), math.sin(yaw)
        tilt = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
        self.R = tilt @ swap
        self.t = torch.tensor(t, dtype=torch.float64)

    def lidar_to_rect(self, pts: torch.Tensor) -> torch.Tensor:
        return (pts.double() @ self.R.T + self.t).to(pts.dtype)

    def rect_to_lidar(self, pts: torch.Tensor) -> torch.Tensor:
        return ((pts.double() - self.t) @ self.R).to(pts.dtype)


def test_limit_period_ranges():
    x = torch.linspace(-20, 20, 4001, dtype=torch.float64)
    for offset, lo in ((0.5, -math.pi), (0.0, 0.0), (1.0, -2 * math.pi)):
        y = limit_period(x, offset, 2 * math.pi)
        assert torch.all(y >= lo) and torch.all(y < lo + 2 * math.pi)
        k = (x - y) / (2 * math.pi)
        torch.testing.assert_close(k, k.round(), atol=1e-9, rtol=0)
    y = limit_period(torch.tensor([math.pi, -math.pi, 3 * math.pi / 2], dtype=torch.float64), 0.5, math.pi)
    assert torch.all(y >= -math.pi / 2) and torch.all(y < math.pi / 2)
    assert float(limit_period(math.pi)) == pytest.approx(-math.pi)


def test_rotate_points_z_single_and_batched(device):
    pts = torch.tensor([[1.0, 0.0, 2.0, 7.0], [0.0, 1.0, -1.0, 8.0]], device=device)
    out = rotate_points_z(pts, math.pi / 2)
    torch.testing.assert_close(out, torch.tensor([[0.0, 1, 2, 7], [-1, 0, -1, 8]], device=device), atol=1e-6, rtol=0)
    batch = torch.stack([pts, pts])  # (2, 2, 4)
    angles = torch.tensor([0.0, math.pi], device=device)
    out = rotate_points_z(batch, angles)
    torch.testing.assert_close(out[0], pts)
    torch.testing.assert_close(out[1, :, :2], -pts[:, :2], atol=1e-6, rtol=0)
    torch.testing.assert_close(out[1, :, 2:], pts[:, 2:])
    with pytest.raises(ValueError, match="argument 'angle'"):
        rotate_points_z(batch, torch.zeros(3))
    with pytest.raises(ValueError, match="argument 'points'"):
        rotate_points_z(torch.zeros(5, 2), 0.0)


def test_corners_order_and_geometry(device):
    b = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]], device=device)
    c = boxes_to_corners(b)[0]
    # heading +90 deg: the front (+dx/2) points along +y, the left (+dy/2) along -x
    expected = torch.tensor(
        [[0, 4, 2.5], [2, 4, 2.5], [2, 0, 2.5], [0, 0, 2.5], [0, 4, 3.5], [2, 4, 3.5], [2, 0, 3.5], [0, 0, 3.5]],
        device=device,
    )
    torch.testing.assert_close(c, expected, atol=1e-6, rtol=0)
    rng = np.random.default_rng(0)
    boxes = torch.as_tensor(random_boxes(rng, 100), device=device)
    corners = boxes_to_corners(boxes)
    torch.testing.assert_close(corners.mean(1), boxes[:, :3])
    torch.testing.assert_close((corners[:, 0] - corners[:, 3]).norm(dim=1), boxes[:, 3])  # length
    torch.testing.assert_close((corners[:, 0] - corners[:, 1]).norm(dim=1), boxes[:, 4])  # width
    torch.testing.assert_close(corners[:, 4, 2] - corners[:, 0, 2], boxes[:, 5])  # height
    bev = boxes_to_bev_corners(boxes)
    x, y = bev[..., 0], bev[..., 1]
    area = 0.5 * (x * y.roll(-1, 1) - x.roll(-1, 1) * y).sum(1)  # CCW -> positive
    torch.testing.assert_close(area, boxes[:, 3] * boxes[:, 4])
    assert boxes_to_corners(torch.zeros(0, 7, device=device)).shape == (0, 8, 3)


def _kitti_camera_corners(cam: np.ndarray) -> np.ndarray:
    """The KITTI devkit's corners of camera boxes [x, y, z, l, h, w, ry] (rect frame), (N, 8, 3)."""
    out = []
    for x, y, z, l, h, w, ry in cam:
        xs = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
        ys = np.array([0, 0, 0, 0, -h, -h, -h, -h])
        zs = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
        R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
        out.append((R @ np.stack([xs, ys, zs])).T + [x, y, z])
    return np.array(out)


def test_camera_lidar_conversion_matches_kitti_corners():
    rng = np.random.default_rng(1)
    n = 50
    cam = np.column_stack(
        [
            rng.uniform(-20, 20, n), rng.uniform(0, 2, n), rng.uniform(3, 60, n),
            rng.uniform(0.5, 5, n), rng.uniform(1, 2, n), rng.uniform(0.5, 2, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )  # fmt: skip
    calib = FakeCalib(yaw=0.0)  # KITTI's heading formula assumes no yaw between the frames
    lidar = boxes_camera_to_lidar(torch.tensor(cam), calib)
    got = boxes_to_corners(lidar)  # (N, 8, 3) LiDAR
    ref = calib.rect_to_lidar(torch.tensor(_kitti_camera_corners(cam).reshape(-1, 3))).reshape(n, 8, 3)
    # same corner sets (orders differ between the conventions): nearest-corner distance
    d = torch.cdist(got, ref).amin(dim=2)
    assert d.max() < 1e-9
    assert torch.all(lidar[:, 6] >= -math.pi) and torch.all(lidar[:, 6] < math.pi)
    # heading: from the rear face centre to the front face centre is +dx along heading
    front = got[:, [0, 1, 4, 5]].mean(1) - got[:, [2, 3, 6, 7]].mean(1)
    ang = torch.atan2(front[:, 1], front[:, 0])
    torch.testing.assert_close(limit_period(ang - lidar[:, 6]), torch.zeros(n, dtype=torch.float64), atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_camera_lidar_round_trip(dtype):
    rng = np.random.default_rng(2)
    lidar = torch.as_tensor(random_boxes(rng, 200, spread=40), dtype=dtype)
    calib = FakeCalib()
    cam = boxes_lidar_to_camera(lidar, calib)
    assert cam.dtype == dtype
    assert torch.all(cam[:, 6] >= -math.pi) and torch.all(cam[:, 6] < math.pi)
    back = boxes_camera_to_lidar(cam, calib)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(back[:, :6], lidar[:, :6], atol=tol, rtol=0)
    dh = limit_period(back[:, 6] - lidar[:, 6])
    assert dh.abs().max() < tol
    # bottom-centre convention: camera y (down) of the location is the box bottom
    bottom = lidar[:, :3].clone()
    bottom[:, 2] -= lidar[:, 5] / 2
    torch.testing.assert_close(cam[:, :3], calib.lidar_to_rect(bottom), atol=tol, rtol=0)
    torch.testing.assert_close(cam[:, 3:6], lidar[:, [3, 5, 4]])


def test_conversion_needs_calib_methods():
    with pytest.raises(ValueError, match="argument 'calib'"):
        boxes_camera_to_lidar(torch.ones(2, 7), object())
    with pytest.raises(ValueError, match=r"argument 'boxes_cam' must be \(N,7\)"):
        boxes_camera_to_lidar(torch.ones(2, 5), FakeCalib())


def test_enlarge_boxes():
    b = torch.tensor([[1.0, 2, 3, 4, 2, 1, 0.5]])
    out = enlarge_boxes(b, 0.2)
    torch.testing.assert_close(out, torch.tensor([[1.0, 2, 3, 4.2, 2.2, 1.2, 0.5]]))
    out = enlarge_boxes(b, (1.0, 0.0, -2.0))
    torch.testing.assert_close(out, torch.tensor([[1.0, 2, 3, 5, 2, 0, 0.5]]))
    assert b[0, 3] == 4  # input untouched
    with pytest.raises(ValueError, match="argument 'extra'"):
        enlarge_boxes(b, [1.0, 2.0])
