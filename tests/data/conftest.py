"""Fixtures of tests/data: a tiny hand-built KITTI layout and a small synthetic set."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from parta2.data.kitti import (
    Calibration,
    KittiObject,
    write_calib,
    write_label,
    write_split,
    write_velodyne,
)
from parta2.geometry import boxes_lidar_to_camera, boxes_to_corners

SYNTH_FRAMES = 4


def objects_from_lidar(boxes: np.ndarray, types: list[str], calib: Calibration,
                       image_size=(375, 1242)) -> list[KittiObject]:
    """LiDAR boxes -> KITTI label objects (2D boxes from the projected corners)."""
    if len(boxes) == 0:
        return []
    t = torch.from_numpy(boxes.astype(np.float64))
    cam = boxes_lidar_to_camera(t, calib).numpy()  # x y z l h w ry
    corners = calib.lidar_to_rect(boxes_to_corners(t).reshape(-1, 3)).reshape(-1, 8, 3)
    bbox = calib.boxes_to_image(corners, image_size).numpy()
    return [
        KittiObject(type=name, truncated=0.0, occluded=0, alpha=0.0, bbox=bbox[i],
                    dimensions=(cam[i, 4], cam[i, 5], cam[i, 3]), location=cam[i, :3],
                    rotation_y=float(cam[i, 6]))
        for i, name in enumerate(types)
    ]


def scene(seed: int, boxes: np.ndarray, per_box: int = 60, ground: int = 3000) -> np.ndarray:
    """Points: a ground plane at z = -1.7 in front of the car plus points on each box."""
    rng = np.random.default_rng(seed)
    g = np.stack([rng.uniform(2, 70, ground), rng.uniform(-30, 30, ground),
                  np.full(ground, -1.7)], 1)
    parts = rng.uniform(0.05, 0.95, (len(boxes), per_box, 3))
    local = (parts - 0.5) * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    obj = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1],
                    local[..., 2]], -1) + boxes[:, None, :3]
    xyz = np.concatenate([g, obj.reshape(-1, 3)])
    return np.concatenate([xyz, rng.random((len(xyz), 1))], 1).astype(np.float32)


def car(x, y, yaw=0.0):
    return [x, y, -1.7 + 0.78, 3.9, 1.6, 1.56, yaw]


def ped(x, y):
    return [x, y, -1.7 + 0.87, 0.8, 0.6, 1.73, 0.3]


def cyc(x, y):
    return [x, y, -1.7 + 0.87, 1.76, 0.6, 1.73, -0.2]


TINY_FRAMES = {
    "000000": ([car(12, 2), car(20, -4, 0.5), ped(8, -1), cyc(15, 5)],
               ["Car", "Car", "Pedestrian", "Cyclist"]),
    "000001": ([car(10, -3, 1.2), car(25, 6), car(30, -2, -0.4)], ["Car", "Van", "Car"]),
    "000002": ([ped(9, 2), ped(11, 3), cyc(18, -5), car(22, 1)],
               ["Pedestrian", "Person_sitting", "Cyclist", "Car"]),
}


def write_dataset(root: Path, frames: dict) -> Path:
    """Write ``{frame_id: (lidar boxes, types)}`` as a KITTI layout (split train = all,
    val = the first frame)."""
    calib = Calibration.typical()
    ids = sorted(frames)
    for i, fid in enumerate(ids):
        boxes, types = frames[fid]
        boxes = np.array(boxes, np.float32)
        write_velodyne(root / "training" / "velodyne" / f"{fid}.bin", scene(i, boxes))
        write_calib(root / "training" / "calib" / f"{fid}.txt", calib)
        objs = objects_from_lidar(boxes, types, calib)
        objs.append(KittiObject(type="DontCare", truncated=-1, occluded=-1, alpha=-10,
                                bbox=(0, 0, 10, 10)))
        write_label(root / "training" / "label_2" / f"{fid}.txt", objs)
    write_split(root / "ImageSets" / "train.txt", ids)
    write_split(root / "ImageSets" / "val.txt", ids[:1])
    return root


def write_tiny(root: Path) -> Path:
    return write_dataset(root, TINY_FRAMES)


def crowded_frames(n: int, per_frame: int, seed: int = 0) -> dict:
    """Random cars/pedestrians/cyclists crowded into x 8..24, y -6..6 (overlap-prone)."""
    rng = np.random.default_rng(seed)
    makers = {"Car": car, "Pedestrian": ped, "Cyclist": cyc}
    frames = {}
    for f in range(n):
        boxes, types = [], []
        while len(boxes) < per_frame:
            t = str(rng.choice(list(makers)))
            b = makers[t](rng.uniform(8, 24), rng.uniform(-6, 6))
            b[6] = rng.uniform(-math.pi, math.pi)
            # keep the frame's own boxes apart (a label never overlaps itself)
            if all(math.hypot(b[0] - o[0], b[1] - o[1]) > 4.5 for o in boxes):
                boxes.append(b)
                types.append(t)
        frames[f"{f:06d}"] = (boxes, types)
    return frames


@pytest.fixture()
def tiny_root(tmp_path) -> Path:
    """A fresh 3-frame KITTI-layout dataset (writable: tests may corrupt it)."""
    return write_tiny(tmp_path / "tiny")


@pytest.fixture(scope="session")
def tiny_root_ro(tmp_path_factory) -> Path:
    """The same tiny dataset, shared by the session, with its GT database built."""
    from parta2.data.database import build_database

    root = write_tiny(tmp_path_factory.mktemp("tiny_ro"))
    build_database(root, progress=False)
    return root


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic KITTI set (parta2.data.synthetic) with its GT database."""
    synthetic = pytest.importorskip("parta2.data.synthetic")
    if not hasattr(synthetic, "generate_dataset"):
        pytest.skip("parta2.data.synthetic.generate_dataset is not built yet")
    from parta2.data.database import build_database

    root = tmp_path_factory.mktemp("synth")
    synthetic.generate_dataset(root, frames=SYNTH_FRAMES, seed=0, val_fraction=0.5,
                               progress=False)
    build_database(root, split="train", progress=False)
    return root




@pytest.fixture(scope="session")
def crowded_root(tmp_path_factory) -> Path:
    """8 frames of 4 objects each, crowded into one area, with the GT database built."""
    from parta2.data.database import build_database

    root = write_dataset(tmp_path_factory.mktemp("crowded"), crowded_frames(8, 4))
    build_database(root, progress=False)
    return root


@pytest.fixture()
def dataset_writer():
    """``write_dataset(root, {frame_id: (lidar boxes, types)})``."""
    return write_dataset
