"""Helpers of the model tests: small hand-made frames and batches.

Imported as the top-level module ``model_testkit`` (``tests/model/conftest.py``
puts this folder on ``sys.path``).

``surface_frame`` samples LiDAR-like points on the visible faces of a few
boxes plus a ground plane, so that the model tests need neither the
simulator nor a dataset on disk. The grids keep the paper architecture and
shrink the area: z stays [-3, 1] m at 0.1 m (40 cells, BEV height 2).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from parta2.config import from_dict, load_yaml
from parta2.data.config import AugmentConfig, DataConfig, SamplerConfig
from parta2.data.pipeline import collate
from parta2.model.config import ModelConfig
from parta2.structures import Batch, Frame

CLASSES = ["Car", "Pedestrian", "Cyclist"]
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
GROUND_Z = -1.73
#: small test grid: x [0, 25.6], y [-12.8, 12.8] at 0.1 m -> (D, H, W) = (40, 256, 256), BEV 32 x 32
SMALL_RANGE = (0.0, -12.8, -3.0, 25.6, 12.8, 1.0)
SMALL_VOXEL = (0.1, 0.1, 0.1)
#: tiny grid for shape tests: (40, 128, 128), BEV 16 x 16
TINY_RANGE = (0.0, -6.4, -3.0, 12.8, 6.4, 1.0)


def data_config(point_cloud_range=SMALL_RANGE, voxel_size=SMALL_VOXEL) -> DataConfig:
    return DataConfig(
        classes=list(CLASSES), point_cloud_range=point_cloud_range, voxel_size=voxel_size,
        max_voxels_train=40000, max_voxels_test=40000, fov_crop=False,
        augment=AugmentConfig(enabled=False), sampler=SamplerConfig(enabled=False),
    )


def model_config(variant: str, **overrides) -> ModelConfig:
    """The small synthetic config's model section (paper architecture), stage I only."""
    raw = load_yaml(CONFIGS / f"parta2_{variant}_synth_small.yaml")["model"]
    raw["stage_one_only"] = True
    raw.update(overrides)
    return from_dict(ModelConfig, raw)


def box_surface_points(box, rng: np.random.Generator, density: float = 60.0) -> np.ndarray:
    """Points on the 4 sides and the top of a LiDAR box (N, 3); ``density`` per m^2."""
    x, y, z, dx, dy, dz, h = (float(v) for v in box)
    faces = []  # (centre offset in the box frame, two spanning half-vectors)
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


def surface_frame(boxes, labels, seed: int = 0, ground: int = 1500, clutter: int = 150,
                  point_cloud_range=SMALL_RANGE, frame_id: str = "000000",
                  density: float = 60.0) -> Frame:
    """A Frame: points on the boxes' surfaces, ``ground`` ground-plane points, clutter."""
    rng = np.random.default_rng(seed)
    x0, y0, _, x1, y1, _ = point_cloud_range
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    parts = [box_surface_points(b, rng, density) for b in boxes]
    if ground:
        parts.append(np.stack([rng.uniform(x0, x1, ground), rng.uniform(y0, y1, ground),
                               GROUND_Z + rng.normal(0, 0.02, ground)], 1))
    if clutter:
        parts.append(np.stack([rng.uniform(x0, x1, clutter), rng.uniform(y0, y1, clutter),
                               rng.uniform(-1.7, 0.5, clutter)], 1))
    xyz = np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, 3), np.float32)
    pts = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1)).astype(np.float32)], 1)
    m = len(boxes)
    labels = np.asarray(labels, np.int64).reshape(m)
    return Frame(
        frame_id=frame_id, points=pts, gt_boxes=boxes,
        gt_names=np.asarray([CLASSES[k - 1] for k in labels], dtype="<U16"), gt_labels=labels,
        difficulty=np.zeros(m, np.int64), occlusion=np.zeros(m, np.int64),
        truncation=np.zeros(m, np.float32), num_points_in_gt=np.full(m, -1, np.int64),
    )


def car(x, y, heading, l=3.9, w=1.6, h=1.56):
    return [x, y, GROUND_Z + h / 2, l, w, h, heading]


def person(x, y, heading, l=0.8, w=0.6, h=1.74):
    return [x, y, GROUND_Z + h / 2, l, w, h, heading]


#: three cars and a pedestrian inside SMALL_RANGE
SCENE_BOXES = [car(8.0, 2.5, 0.2), car(14.0, -4.0, 1.7), car(20.0, 5.0, -0.6, l=4.3, w=1.8),
               person(12.0, 0.0, 0.3)]
SCENE_LABELS = [1, 1, 1, 2]


def make_batch(frames, training: bool, point_cloud_range=SMALL_RANGE) -> Batch:
    return collate(frames, data_config(point_cloud_range), training=training)


def simulated_frame(seed: int = 1, index: int = 0, point_cloud_range=SMALL_RANGE,
                    ground_keep: float = 1.0) -> Frame:
    """A frame of the synthetic LiDAR world (``parta2.data.synthetic``): its points inside
    ``point_cloud_range`` (a random ``ground_keep`` share of the ground returns, to keep
    CPU tests small) and the GT boxes of the target classes centred inside the range."""
    from parta2.data.synthetic import simulate_frame

    sim = simulate_frame(seed=seed, index=index)
    x0, y0, z0, x1, y1, z1 = point_cloud_range
    names = [o.type for o in sim.labelled]
    b = sim.boxes.astype(np.float32)
    keep = np.array([n in CLASSES for n in names], bool)
    keep &= (b[:, 0] >= x0) & (b[:, 0] < x1) & (b[:, 1] >= y0) & (b[:, 1] < y1)
    boxes = b[keep]
    labels = np.array([CLASSES.index(n) + 1 for n, k in zip(names, keep) if k], np.int64)
    pts = sim.points
    inr = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
    if ground_keep < 1.0:
        rng = np.random.default_rng(seed)
        inr &= (sim.point_owner >= 0) | (rng.uniform(size=len(pts)) < ground_keep)
    m = len(boxes)
    return Frame(
        frame_id=f"{index:06d}", points=pts[inr].astype(np.float32), gt_boxes=boxes,
        gt_names=np.asarray([CLASSES[k - 1] for k in labels], dtype="<U16"), gt_labels=labels,
        difficulty=np.zeros(m, np.int64), occlusion=np.zeros(m, np.int64),
        truncation=np.zeros(m, np.float32), num_points_in_gt=np.full(m, -1, np.int64),
    )
