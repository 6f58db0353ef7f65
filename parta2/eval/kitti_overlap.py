"""Overlaps of the KITTI metric (``shared/specs/kitti-eval.md`` §4), float64.

Computed only for same-frame (detection, GT) pairs, all frames in one batch.

- image (2D): intersection ``w·h`` with ``w = min(x2) - max(x1)`` (0 if w <= 0 or
  h <= 0, no +1 pixel); criterion −1 IoU, criterion 0 ``inter / area(det)``
  (DontCare).
- BEV: the rectangle in the camera (x, z) plane with corners ``(±l/2, ±w/2)``
  rotated by ``x' = cos·cx + sin·cz + x``, ``z' = −sin·cx + cos·cz + z``; exact
  polygon IoU from :mod:`parta2.geometry`.
- 3D: BEV intersection × overlap of the camera-y extents ``[y − h, y]`` (y is
  the bottom, y points down) over ``h·w·l`` volumes.

Camera boxes are (N, 7) ``x, y, z, h, w, l, ry`` (KITTI label order: bottom
centre, then dimensions h w l). The map to the geometry's LiDAR-style box
``(X, Y, Z, dx, dy, dz, heading)`` is the isometry X = x, Y = z, Z = −y, so
``(x, z, h/2 − y, l, w, h, −ry)``: the object's length axis ``(cos ry, −sin ry)``
in (x, z) is ``(cos heading, sin heading)`` in (X, Y), and the y extent
``[y − h, y]`` becomes the Z extent ``[−y, h − y]``. Boxes with a non-positive
l or w (or h, for 3D), e.g. DontCare dummies, overlap nothing.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "same_frame_pairs",
    "image_overlap_aligned",
    "camera_to_geometry_boxes",
    "box3d_overlap_aligned",
    "pair_overlaps",
    "pair_overlaps_bev_3d",
    "bev_iou_camera",
]

# Slack of the bounding-circle prefilter (relative), so that rounding never drops
# a pair that truly overlaps; pairs it keeps are clipped exactly anyway.
_PREFILTER_SLACK = 1e-6


def same_frame_pairs(gt_frame: np.ndarray, det_frame: np.ndarray, gt_index: np.ndarray,
                     det_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All same-frame (GT, detection) index pairs among the given boxes.

    Args:
        gt_frame: (G,) int64 frame of every GT (non-decreasing).
        det_frame: (D,) int64 frame of every detection (non-decreasing).
        gt_index: (g,) sorted GT indices to pair; det_index: (d,) sorted det indices.

    Returns:
        ``(pair_gt, pair_det)`` (P,) int64, sorted by GT then detection.
    """
    n_frames = int(max(gt_frame.max(initial=-1), det_frame.max(initial=-1))) + 1
    df = det_frame[det_index]
    nd = np.bincount(df, minlength=n_frames)
    first = np.concatenate([[0], np.cumsum(nd)[:-1]])  # position of frame f's first det
    gf = gt_frame[gt_index]
    reps = nd[gf]
    pair_gt = np.repeat(gt_index, reps)
    block = np.repeat(np.cumsum(reps) - reps, reps)
    within = np.arange(pair_gt.size) - block
    pair_det = det_index[np.repeat(first[gf], reps) + within]
    return pair_gt.astype(np.int64), pair_det.astype(np.int64)


def image_overlap_aligned(det: np.ndarray, other: np.ndarray, criterion: int = -1) -> np.ndarray:
    """2D overlap of row pairs, (P, 4) ``x1, y1, x2, y2`` each -> (P,) float64.

    ``criterion`` −1: IoU; 0: intersection / area(det) ([DK] ``boxoverlap``).
    0/0 gives NaN, which compares false with every threshold, as in C++.
    """
    det = np.asarray(det, dtype=np.float64).reshape(-1, 4)
    other = np.asarray(other, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(det[:, 2], other[:, 2]) - np.maximum(det[:, 0], other[:, 0])
    ih = np.minimum(det[:, 3], other[:, 3]) - np.maximum(det[:, 1], other[:, 1])
    hit = (iw > 0) & (ih > 0)
    inter = np.where(hit, iw * ih, 0.0)
    area_d = (det[:, 2] - det[:, 0]) * (det[:, 3] - det[:, 1])
    if criterion == -1:
        area_o = (other[:, 2] - other[:, 0]) * (other[:, 3] - other[:, 1])
        denom = area_d + area_o - inter
    elif criterion == 0:
        denom = area_d
    else:
        raise ValueError(f"criterion must be -1 or 0, got {criterion}")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(hit, inter / np.where(hit, denom, 1.0), 0.0)


def camera_to_geometry_boxes(cam: np.ndarray) -> np.ndarray:
    """(N, 7) camera ``x, y, z, h, w, l, ry`` -> (N, 7) ``x, z, h/2 − y, l, w, h, −ry`` (see top)."""
    cam = np.asarray(cam, dtype=np.float64).reshape(-1, 7)
    x, y, z, h, w, l, ry = cam.T
    return np.stack([x, z, 0.5 * h - y, l, w, h, -ry], axis=1)


def box3d_overlap_aligned(det_cam: np.ndarray, gt_cam: np.ndarray, metric: str) -> np.ndarray:
    """BEV or 3D IoU of row pairs of camera boxes, (P, 7) each -> (P,) float64."""
    return pair_overlaps(camera_to_geometry_boxes(det_cam), camera_to_geometry_boxes(gt_cam),
                         np.arange(len(det_cam)), np.arange(len(gt_cam)), metric)


def pair_overlaps(det_boxes: np.ndarray, gt_boxes: np.ndarray, pair_det: np.ndarray,
                  pair_gt: np.ndarray, metric: str) -> np.ndarray:
    """BEV or 3D IoU of the pairs ``(det_boxes[pair_det[i]], gt_boxes[pair_gt[i]])``.

    Args:
        det_boxes, gt_boxes: (D, 7), (G, 7) boxes from :func:`camera_to_geometry_boxes`.
        pair_det, pair_gt: (P,) indices.
        metric: ``"bev"`` or ``"3d"``.

    Returns:
        (P,) float64. Pairs whose bounding circles (and, for 3D, height extents)
        do not overlap are 0 without clipping; the rest go to
        :func:`parta2.geometry.iou_bev_aligned` / :func:`~parta2.geometry.iou_3d_aligned`
        in one float64 batch.
    """
    from parta2.geometry import iou_3d_aligned, iou_bev_aligned

    if metric not in ("bev", "3d"):
        raise ValueError(f"metric must be 'bev' or '3d', got {metric!r}")
    a, b = det_boxes, gt_boxes
    ok_a = (a[:, 3] > 0) & (a[:, 4] > 0)
    ok_b = (b[:, 3] > 0) & (b[:, 4] > 0)
    if metric == "3d":
        ok_a &= a[:, 5] > 0
        ok_b &= b[:, 5] > 0
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    pd, pg = pair_det, pair_gt
    dist2 = (a[pd, 0] - b[pg, 0]) ** 2 + (a[pd, 1] - b[pg, 1]) ** 2
    keep = (dist2 < (ra[pd] + rb[pg]) ** 2 * (1 + _PREFILTER_SLACK)) & ok_a[pd] & ok_b[pg]
    if metric == "3d":
        top = np.minimum(a[pd, 2] + 0.5 * a[pd, 5], b[pg, 2] + 0.5 * b[pg, 5])
        bot = np.maximum(a[pd, 2] - 0.5 * a[pd, 5], b[pg, 2] - 0.5 * b[pg, 5])
        keep &= top > bot
    idx = np.flatnonzero(keep)
    out = np.zeros(pd.size)
    if idx.size:
        fn = iou_bev_aligned if metric == "bev" else iou_3d_aligned
        out[idx] = fn(torch.from_numpy(a[pd[idx]]), torch.from_numpy(b[pg[idx]])).numpy()
    return out


def pair_overlaps_bev_3d(det_boxes: np.ndarray, gt_boxes: np.ndarray, pair_det: np.ndarray,
                         pair_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BEV and 3D IoU of the pairs at the cost of one polygon clipping.

    The BEV IoU comes from :func:`parta2.geometry.iou_bev_aligned`; the BEV
    intersection is recovered from it, ``I = iou·(A + B) / (1 + iou)`` (a few
    ulp of float64), and the 3D IoU follows spec §4:
    ``I·dz_overlap / (V_a + V_b − I·dz_overlap)``. Agrees with
    :func:`parta2.geometry.iou_3d_aligned` to ~1e-15 (tested).

    Returns:
        ``(bev, iou3d)`` (P,) float64 each.
    """
    a, b = det_boxes[pair_det], gt_boxes[pair_gt]
    bev = pair_overlaps(det_boxes, gt_boxes, pair_det, pair_gt, "bev")
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    inter = bev * (area_a + area_b) / (1.0 + bev)
    top = np.minimum(a[:, 2] + 0.5 * a[:, 5], b[:, 2] + 0.5 * b[:, 5])
    bot = np.maximum(a[:, 2] - 0.5 * a[:, 5], b[:, 2] - 0.5 * b[:, 5])
    inter3 = inter * np.maximum(top - bot, 0.0)
    union = area_a * a[:, 5] + area_b * b[:, 5] - inter3
    ok = (bev > 0) & (a[:, 5] > 0) & (b[:, 5] > 0) & (union > 0)
    iou3 = np.where(ok, inter3 / np.where(ok, union, 1.0), 0.0)
    return bev, iou3


def bev_iou_camera(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV IoU of camera-plane boxes ``[x, z, l, w, ry]`` ([RI]'s input), (N,5)x(M,5)->(N,M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    ia, ib = np.meshgrid(np.arange(a.shape[0]), np.arange(b.shape[0]), indexing="ij")

    def cam(r: np.ndarray) -> np.ndarray:  # [x, z, l, w, ry] -> x, y=0, z, h=1, w, l, ry
        return np.stack([r[:, 0], np.zeros(len(r)), r[:, 1], np.ones(len(r)), r[:, 3], r[:, 2],
                         r[:, 4]], axis=1)

    ov = box3d_overlap_aligned(cam(a[ia.ravel()]), cam(b[ib.ravel()]), "bev")
    return ov.reshape(a.shape[0], b.shape[0])
