"""Shared helpers of the model tests: small hand-made frames and batches.

``surface_frame`` samples LiDAR-like points on the visible faces of a few
boxes plus a ground plane, so that the model tests need neither the
simulator nor a dataset on disk. Grid of the small configs: x [0, 40.96],
y [-20.48, 20.48], z [-3, 1] at 0.16 x 0.16 x 0.1 m -> (D, H, W) = (40, 256, 256).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from parta2.data.config import AugmentConfig, DataConfig, SamplerConfig
from parta2.structures import Frame

SMALL_RANGE = (0.0, -20.48, -3.0, 40.96, 20.48, 1.0)
SMALL_VOXEL = (0.16, 0.16, 0.1)
GROUND_Z = -1.73


def small_data_config(classes=("Car", "Pedestrian", "Cyclist"), **kw) -> DataConfig:
    return DataConfig(
        classes=list(classes), point_cloud_range=SMALL_RANGE, voxel_size=SMALL_VOXEL,
        max_voxels_train=40000, max_voxels_test=40000, fov_crop=False,
        augment=AugmentConfig(enabled=False), sampler=SamplerConfig(enabled=False), **kw,
    )


def box_surface_points(box: np.ndarray, rng: np.random.Generator, density: float = 60.0) -> np.ndarray:
    """Points on the 4 sides and the top of a LiDAR box (N, 3); ``density`` per m^2."""
    x, y, z, dx, dy, dz, h = box
    faces = []
    # (centre offset in box frame, two spanning half-vectors)
    for sgn in (-1, 1):
        faces.append(((sgn * dx / 2, 0, 0), (0, dy / 2, 0), (0, 0, dz / 2)))
        faces.append(((0, sgn * dy / 2, 0), (dx / 2, 0, 0), (0, 0, dz / 2)))
    faces.append(((0, 0, dz / 2), (dx / 2, 0, 0), (0, dy / 2, 0)))
    pts = []
    for c, u, v in faces:
        area = 4 * np.linalg.norm(u) * np.linalg.norm(v)
        n = max(int(area * density), 8)
        a, b = rng.uniform(-1, 1, (2, n, 1))
        pts.append(np.asarray(c) + a * np.asarray(u) + b * np.asarray(v))
    p = np.concatenate(pts)
    cos, sin = math.cos(h), math.sin(h)
    rot = np.array([[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]])
    return p @ rot.T + np.array([x, y, z])


def surface_frame(boxes, labels, names, seed: int = 0, ground: int = 6000, clutter: int = 300,
                  frame_id: str = "000000", density: float = 60.0) -> Frame:
    """A Frame with points on the boxes' surfaces, ``ground`` ground-plane points and clutter."""
    rng = np.random.default_rng(seed)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    parts = [box_surface_points(b, rng, density) for b in boxes]
    if ground:
        g = np.stack([rng.uniform(0.5, 40.0, ground), rng.uniform(-20, 20, ground),
                      np.full(ground, GROUND_Z) + rng.normal(0, 0.02, ground)], 1)
        parts.append(g)
    if clutter:
        c = np.stack([rng.uniform(0.5, 40, clutter), rng.uniform(-20, 20, clutter),
                      rng.uniform(-1.7, 0.5, clutter)], 1)
        parts.append(c)
    xyz = np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, 3), np.float32)
    pts = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1)).astype(np.float32)], 1)
    m = len(boxes)
    return Frame(
        frame_id=frame_id, points=pts, gt_boxes=boxes,
        gt_names=np.asarray(names, dtype="<U16").reshape(m), gt_labels=np.asarray(labels, np.int64).reshape(m),
        difficulty=np.zeros(m, np.int64), occlusion=np.zeros(m, np.int64),
        truncation=np.zeros(m, np.float32), num_points_in_gt=np.full(m, -1, np.int64),
    )


def car_box(x, y, heading, l=3.9, w=1.6, h=1.56):
    return [x, y, GROUND_Z + h / 2, l, w, h, heading]


SCENE_BOXES = [
    car_box(10.0, 3.0, 0.2),
    car_box(18.0, -5.0, 1.7),
    car_box(25.0, 6.0, -0.6, l=4.3, w=1.8),
    [14.0, -1.0, GROUND_Z + 0.87, 0.8, 0.6, 1.74, 0.3],
    [22.0, 0.0, GROUND_Z + 0.87, 1.76, 0.6, 1.73, 2.5],
]
SCENE_LABELS = [1, 1, 1, 2, 3]
SCENE_NAMES = ["Car", "Car", "Car", "Pedestrian", "Cyclist"]


@pytest.fixture
def scene_frame() -> Frame:
    return surface_frame(SCENE_BOXES, SCENE_LABELS, SCENE_NAMES, seed=0)
