"""Shared helpers of the geometry tests: devices, random boxes, shapely references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

DEVICES = [
    "cpu",
    pytest.param(
        "cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    ),
]


@pytest.fixture(autouse=True)
def _single_thread():
    """Run these many small-tensor tests on one intra-op thread (restored afterwards).

    On the shared 2-core machine, torch's 2-thread pool under contention makes
    small elementwise ops 5-10x slower than one thread; results do not depend on it.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


def random_boxes(rng: np.random.Generator, n: int, spread: float = 3.0) -> np.ndarray:
    """(n, 7) float64 LiDAR boxes with centres in [-spread, spread]^2, sizes 0.1..4 m."""
    b = np.empty((n, 7))
    b[:, 0:2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-1, 1, n)
    b[:, 3:6] = rng.uniform(0.1, 4.0, (n, 3))
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def bev_polygons(boxes: np.ndarray) -> np.ndarray:
    """Shapely polygons of the BEV rectangles of (n, 7) boxes, computed independently."""
    boxes = np.asarray(boxes, dtype=np.float64)
    sx = np.array([0.5, 0.5, -0.5, -0.5])
    sy = np.array([-0.5, 0.5, 0.5, -0.5])
    lx = boxes[:, 3:4] * sx
    ly = boxes[:, 4:5] * sy
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    x = boxes[:, 0:1] + lx * c - ly * s
    y = boxes[:, 1:2] + lx * s + ly * c
    return shapely.polygons(np.stack([x, y], axis=-1))


def shapely_iou_aligned(a: np.ndarray, b: np.ndarray, three_d: bool = False) -> np.ndarray:
    """Reference BEV / 3D IoU of row pairs of (n, 7) boxes with shapely."""
    pa, pb = bev_polygons(a), bev_polygons(b)
    inter = shapely.area(shapely.intersection(pa, pb))
    if three_d:
        top = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        bot = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        inter = inter * np.clip(top - bot, 0, None)
        va, vb = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    else:
        va, vb = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    union = va + vb - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def shapely_iou_pairwise(a: np.ndarray, b: np.ndarray, three_d: bool = False) -> np.ndarray:
    """Reference (n, m) IoU matrix with shapely (pairs farther apart than the sum of their
    half diagonals cannot overlap and are 0 without calling shapely)."""
    n, m = a.shape[0], b.shape[0]
    ra, rb = np.hypot(a[:, 3], a[:, 4]) / 2, np.hypot(b[:, 3], b[:, 4]) / 2
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    ia, ib = np.nonzero(dist <= (ra[:, None] + rb[None, :]) * 1.01 + 1e-6)
    out = np.zeros((n, m))
    out[ia, ib] = shapely_iou_aligned(a[ia], b[ib], three_d)
    return out
