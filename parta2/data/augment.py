"""Global training augmentations of a frame (DESIGN.md §4), numpy, LiDAR frame.

Every augmentation moves the points and the boxes by the same rigid (or
similarity) transform about the sensor origin, so a point inside a box stays
inside it — with the same intra-object part location under rotation and scaling; the
flip mirrors the box, so its part location (u, v, w) becomes (u, 1 - v, w):

* flip about the x axis: ``y -> -y``, ``heading -> -heading``;
* rotation by ``a`` about +z: xy rotated counter-clockwise, ``heading += a``;
* scaling by ``s``: ``xyz *= s``, ``(x, y, z, dx, dy, dz) *= s``.

Headings are wrapped to [-pi, pi) with ``parta2.geometry.limit_period``.
The random draws come from one ``numpy.random.Generator`` per sample, always
in the same order (flip coin, angle, scale — each drawn whether or not the
augmentation is enabled), so switching one augmentation off does not change
the others' draws.

Shapes: points (N, 3+C) float32 ``x, y, z, ...``; boxes (M, 7) float32.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from parta2.data.config import AugmentConfig
from parta2.structures import Frame

__all__ = [
    "flip_x",
    "rotate_z",
    "scale",
    "random_flip_x",
    "random_rotation",
    "random_scaling",
    "augment_frame",
]


def _wrap(heading: np.ndarray) -> np.ndarray:
    from parta2.geometry import limit_period

    return limit_period(torch.from_numpy(np.asarray(heading)), 0.5, 2 * np.pi).numpy()


def _rotate_xy(xy: np.ndarray, angle: float) -> np.ndarray:
    """(N, 2) rotated CCW by ``angle``, float64 arithmetic, element-wise (no BLAS call: numpy's
    BLAS threads thrash in DataLoader workers on a busy machine)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
    return np.stack([c * x - s * y, s * x + c * y], axis=1).astype(xy.dtype)


def flip_x(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror about the x axis (the xz plane): y -> -y, heading -> -heading. Returns copies."""
    points = points.copy()
    boxes = boxes.copy()
    points[:, 1] = -points[:, 1]
    boxes[:, 1] = -boxes[:, 1]
    boxes[:, 6] = _wrap(-boxes[:, 6])
    return points, boxes


def rotate_z(
    points: np.ndarray, boxes: np.ndarray, angle: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate by ``angle`` radians counter-clockwise about +z through the origin. Returns copies."""
    points = points.copy()
    boxes = boxes.copy()
    points[:, :2] = _rotate_xy(points[:, :2], angle)
    boxes[:, :2] = _rotate_xy(boxes[:, :2], angle)
    boxes[:, 6] = _wrap(boxes[:, 6] + np.asarray(angle, dtype=boxes.dtype))
    return points, boxes


def scale(points: np.ndarray, boxes: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale xyz and box centres/sizes by ``factor`` about the origin. Returns copies."""
    points = points.copy()
    boxes = boxes.copy()
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    return points, boxes


def random_flip_x(points, boxes, rng: np.random.Generator, prob: float = 0.5, enabled=True):
    """:func:`flip_x` with probability ``prob`` (one draw from ``rng``)."""
    do = rng.random() < prob
    return flip_x(points, boxes) if (enabled and do) else (points, boxes)


def random_rotation(points, boxes, rng: np.random.Generator, rot_range=(-np.pi / 4, np.pi / 4),
                    enabled=True):
    """:func:`rotate_z` by an angle ~ U[rot_range] (one draw from ``rng``)."""
    angle = rng.uniform(rot_range[0], rot_range[1])
    return rotate_z(points, boxes, angle) if enabled else (points, boxes)


def random_scaling(points, boxes, rng: np.random.Generator, scale_range=(0.95, 1.05),
                   enabled=True):
    """:func:`scale` by a factor ~ U[scale_range] (one draw from ``rng``)."""
    factor = rng.uniform(scale_range[0], scale_range[1])
    return scale(points, boxes, factor) if enabled else (points, boxes)


def augment_frame(frame: Frame, cfg: AugmentConfig, rng: np.random.Generator) -> Frame:
    """Flip, rotate, scale (in that order) the points and GT boxes of ``frame``.

    Returns a new Frame; ``frame`` is not modified. ``annos`` (camera-frame
    labels for evaluation) and ``calib`` are left as they are — they describe
    the original, un-augmented frame.
    """
    points, boxes = frame.points, frame.gt_boxes
    on = cfg.enabled
    points, boxes = random_flip_x(points, boxes, rng, cfg.flip_prob, on and cfg.flip)
    points, boxes = random_rotation(points, boxes, rng, cfg.rotation_range, on and cfg.rotation)
    points, boxes = random_scaling(points, boxes, rng, cfg.scaling_range, on and cfg.scaling)
    return dataclasses.replace(frame, points=points, gt_boxes=boxes)
