"""Helpers of tests/viz: a hand-built scene, KITTI objects, headless Chromium, PNG reading."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import torch

from parta2.data.kitti import KittiObject
from parta2.geometry import boxes_lidar_to_camera

CAR = np.array([[20.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3]])  # one LiDAR box in front, left
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-dev-shm-usage", "--window-size=800,600", "--virtual-time-budget=3000",
]


def scene(seed: int = 0, boxes: np.ndarray = CAR, per_box: int = 400,
          ground: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """``(points (N, 4), part (N, 3) NaN off-object)``: ground at z = -1.7 plus points in boxes."""
    rng = np.random.default_rng(seed)
    g = np.stack([rng.uniform(3, 40, ground), rng.uniform(-15, 15, ground),
                  np.full(ground, -1.7)], 1)
    part = rng.uniform(0.05, 0.95, (len(boxes), per_box, 3))
    local = (part - 0.5) * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    obj = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1],
                    local[..., 2]], -1) + boxes[:, None, :3]
    xyz = np.concatenate([g, obj.reshape(-1, 3)])
    parts = np.concatenate([np.full((ground, 3), np.nan), part.reshape(-1, 3)])
    pts = np.concatenate([xyz, rng.random((len(xyz), 1))], 1).astype(np.float32)
    return pts, parts


def kitti_objects(boxes: np.ndarray, types: list[str], calib, scores=None) -> list[KittiObject]:
    """LiDAR boxes -> KITTI label objects (camera frame; 2D boxes not meaningful)."""
    cam = boxes_lidar_to_camera(torch.from_numpy(boxes.astype(np.float64)), calib).numpy()
    return [KittiObject(type=t, truncated=0.0, occluded=0, alpha=0.0, bbox=(100, 100, 200, 200),
                        dimensions=(cam[i, 4], cam[i, 5], cam[i, 3]), location=cam[i, :3],
                        rotation_y=float(cam[i, 6]),
                        score=None if scores is None else float(scores[i]))
            for i, t in enumerate(types)]


def chromium() -> str | None:
    """The Chromium binary, or None (tests that need it skip)."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def run_chromium(url: str, tmp: Path, screenshot: Path | None = None) -> str:
    """Load ``url`` headless; write ``screenshot`` or return the DOM after the scripts ran."""
    exe = chromium()
    assert exe is not None
    profile = tmp / f"profile-{len(list(tmp.glob('profile-*')))}"
    out = [f"--screenshot={screenshot}"] if screenshot is not None else ["--dump-dom"]
    proc = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *out, url],
                          capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise AssertionError(f"chromium exited {proc.returncode}: {proc.stderr[-2000:]}")
    return proc.stdout


def read_png(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG."""
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    if img.dtype != np.uint8:
        img = np.round(img * 255).astype(np.uint8)
    return img[..., :3]
