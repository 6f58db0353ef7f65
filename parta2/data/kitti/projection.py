"""2D image boxes of 3D LiDAR boxes, clipped to the camera's near plane.

The 2D box of a 3D box is the extent of its 8 corners projected through P2 — and, for
a box crossing the camera's near plane (rect z = ``NEAR_PLANE``), of the points where
its 12 edges cross that plane instead of the corners behind it: a corner behind the
camera projects to the wrong side of the image, and the plain corner extent of such a
box is the whole image. Then clipped to ``[0, W-1] x [0, H-1]``. The synthetic labels
(``parta2.data.synthetic.labels``) and the KITTI result files
(``parta2.data.kitti.frame.detections_to_kitti``) both use it, so a perfect detection
has its label's 2D box.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from parta2.data.kitti.calibration import Calibration
from parta2.geometry import boxes_to_corners

__all__ = ["NEAR_PLANE", "ImageBoxes", "project_lidar_boxes"]

NEAR_PLANE = 0.1  # m, rect z of the camera's near clipping plane
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


class ImageBoxes(NamedTuple):
    """Per box: ``unclipped`` (M, 4) and ``clipped`` (M, 4) ``x1, y1, x2, y2`` pixels,
    ``truncation`` (M,) = 1 - area(clipped) / area(unclipped) in [0, 1] (1 when out of
    view), ``in_view`` (M,) bool (some part in front of the near plane and a non-empty
    clipped box)."""

    unclipped: np.ndarray
    clipped: np.ndarray
    truncation: np.ndarray
    in_view: np.ndarray


def project_lidar_boxes(boxes, calib: Calibration, image_size: tuple[int, int]) -> ImageBoxes:
    """2D boxes (module doc) of LiDAR boxes ``(M, 7)`` (numpy or torch) in image_2 of
    ``image_size = (height, width)``."""
    b = np.asarray(boxes.detach().cpu() if isinstance(boxes, torch.Tensor) else boxes,
                   dtype=np.float64).reshape(-1, 7)
    m = b.shape[0]
    if m == 0:
        z4 = np.zeros((0, 4))
        return ImageBoxes(z4, z4.copy(), np.zeros(0), np.zeros(0, bool))
    corners = boxes_to_corners(torch.from_numpy(b)).numpy()  # (M, 8, 3)
    rect = calib.lidar_to_rect(corners.reshape(-1, 3)).reshape(m, 8, 3)
    a, c = rect[:, _EDGES[:, 0]], rect[:, _EDGES[:, 1]]  # (M, 12, 3) edge ends
    za, zc = a[..., 2] - NEAR_PLANE, c[..., 2] - NEAR_PLANE
    crossing = (za * zc) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crossing, za / (za - zc), 0.0)
    cut = a + s[..., None] * (c - a)  # (M, 12, 3) points on the near plane
    cand = np.concatenate([rect, cut], axis=1)  # (M, 20, 3)
    valid = np.concatenate([rect[..., 2] >= NEAR_PLANE, crossing], axis=1)
    cand = np.where(valid[..., None], cand, np.array([0.0, 0.0, 1.0]))
    uv, _ = calib.rect_to_image(cand.reshape(-1, 3))
    uv = uv.reshape(m, 20, 2)
    lo = np.where(valid[..., None], uv, np.inf).min(axis=1)
    hi = np.where(valid[..., None], uv, -np.inf).max(axis=1)
    unclipped = np.concatenate([lo, hi], axis=1)
    h, w = image_size
    clipped = unclipped.copy()
    clipped[:, 0::2] = np.clip(clipped[:, 0::2], 0, w - 1)
    clipped[:, 1::2] = np.clip(clipped[:, 1::2], 0, h - 1)
    cw, ch = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    in_view = valid.any(axis=1) & (cw > 0) & (ch > 0)
    full = (unclipped[:, 2] - unclipped[:, 0]) * (unclipped[:, 3] - unclipped[:, 1])
    area_u = np.where(in_view, full, 1.0)
    trunc = np.where(in_view, 1.0 - (cw * ch) / np.maximum(area_u, 1e-12), 1.0)
    return ImageBoxes(unclipped, clipped, np.clip(trunc, 0.0, 1.0), in_view)
