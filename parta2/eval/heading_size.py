"""Heading and size figures of detections against KITTI labels.

What a detector trained on the simulated world learnt about orientation and size,
beyond AP: detections of one class are matched one-to-one to the labels of that
class in the same frame (greedy by score, 3D IoU >= ``MATCH_IOU``), then

- ``median_heading_error``: median |wrapped(pred yaw - label yaw)| of the matches
  (radians, in [0, pi]); ``share_flipped``: matches more than 90 deg off (a box
  that fits but points backwards); ``median_axis_error``: the same with the
  direction ignored (in [0, pi/2]: how well the box's axis is found);
- ``flipped_by_view``: ``share_flipped`` by the angle between the label's heading and the
  line of sight from the sensor (folded to [0, 90] deg): ``end_on`` (< 30 deg: the front or
  the back faces the sensor), ``oblique`` (30-60), ``side_on`` (> 60), each with its
  ``cars`` and ``flipped`` share (None for none) -- whether the direction is found where the
  car's ends are seen;
- ``size_std_ratio``: std of the matched predictions' l, w, h over the std of the
  matched labels' (1: the detector reproduces the size spread; ~0: it predicts one
  size for all, the anchor's; the issue's target is >= 0.5);
- ``ap_3d_r40_moderate``: KITTI 3D AP (R40, moderate; IoU 0.7 for Car) from
  :func:`parta2.eval.kitti.evaluate`.

Inputs are KITTI label arrays as :func:`parta2.eval.kitti.read_folders` gives them,
``(types, values)`` per frame with values (N, 15) ``truncated, occluded, alpha,
x1, y1, x2, y2, h, w, l, x, y, z, rotation_y, score`` in the camera frame.
Shapes: G labels, D detections of one frame; P matched pairs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from parta2.eval.kitti_overlap import camera_to_geometry_boxes
from parta2.geometry import iou_3d

MATCH_IOU = 0.5  # loose enough that a box with a wrong heading or size still matches
MIN_SCORE = 0.3  # detections below this score are not matched (the demo draws >= 0.3)
#: (name, from, to) degrees between a label's heading and the line of sight, folded to [0, 90].
VIEW_BINS = (("end_on", 0.0, 30.0), ("oblique", 30.0, 60.0), ("side_on", 60.0, 90.001))


def _boxes(types: Sequence[str], values: np.ndarray, cls: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows of type ``cls`` as geometry boxes (G, 7) ``x, y, z, l, w, h, yaw`` and scores."""
    keep = np.array([t.lower() == cls.lower() for t in types], bool).reshape(-1)
    v = values[keep]
    cam = v[:, [10, 11, 12, 7, 8, 9, 13]]  # x, y, z, h, w, l, ry
    return camera_to_geometry_boxes(cam), v[:, 14]


def match(gt: np.ndarray, det: np.ndarray, scores: np.ndarray,
          min_iou: float = MATCH_IOU) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches, highest score first: ``(gt_index (P,), det_index (P,))``."""
    if len(gt) == 0 or len(det) == 0:
        z = np.zeros(0, np.int64)
        return z, z
    iou = iou_3d(torch.from_numpy(det), torch.from_numpy(gt)).numpy()  # (D, G)
    taken = np.zeros(len(gt), bool)
    gi, di = [], []
    for d in np.argsort(-scores, kind="stable"):
        row = np.where(taken, -1.0, iou[d])
        g = int(np.argmax(row))
        if row[g] >= min_iou:
            taken[g] = True
            gi.append(g)
            di.append(int(d))
    return np.array(gi, np.int64), np.array(di, np.int64)


def heading_size_report(gt_annos: Sequence, det_annos: Sequence, cls: str = "Car",
                        min_iou: float = MATCH_IOU, min_score: float = MIN_SCORE) -> dict:
    """The figures of the module docstring (without AP) over aligned frame lists."""
    gt_all, gt_m, det_m = [], [], []
    for (gt_types, gt_values), (det_types, det_values) in zip(gt_annos, det_annos, strict=True):
        g, _ = _boxes(gt_types, gt_values, cls)
        d, s = _boxes(det_types, det_values, cls)
        keep = ~(s < min_score)  # NaN scores (label files) are kept
        d, s = d[keep], np.nan_to_num(s[keep], nan=1.0)
        gi, di = match(g, d, s, min_iou)
        gt_all.append(g)
        gt_m.append(g[gi])
        det_m.append(d[di])
    gt_all, gt_m, det_m = (np.concatenate(x) if x else np.zeros((0, 7))
                           for x in (gt_all, gt_m, det_m))
    out: dict = {"class": cls, "labels": len(gt_all), "matched": len(gt_m),
                 "match_iou": min_iou, "min_score": min_score}
    if len(gt_m) == 0:
        return out | {"median_heading_error": None, "share_flipped": None,
                      "median_axis_error": None, "size_std_ratio": None,
                      "flipped_by_view": None}
    err = np.abs(np.angle(np.exp(1j * (det_m[:, 6] - gt_m[:, 6]))))
    flipped = err > np.pi / 2
    sight = np.abs(np.angle(np.exp(1j * (gt_m[:, 6] - np.arctan2(gt_m[:, 1], gt_m[:, 0])))))
    view = np.degrees(np.minimum(sight, np.pi - sight))  # [0, 90]: 0 = seen end-on
    by_view = {}
    for name, lo, hi in VIEW_BINS:
        sel = (view >= lo) & (view < hi)
        by_view[name] = {"cars": int(sel.sum()),
                         "flipped": float(flipped[sel].mean()) if sel.any() else None}
    gt_std = gt_m[:, 3:6].std(0)
    ratio = det_m[:, 3:6].std(0) / np.where(gt_std > 0, gt_std, np.nan)
    return out | {
        "median_heading_error": float(np.median(err)),
        "share_flipped": float(flipped.mean()),
        "flipped_by_view": by_view,
        "median_axis_error": float(np.median(np.minimum(err, np.pi - err))),
        "size_std_ratio": dict(zip("lwh", (float(r) for r in ratio))),
        "label_size_std": dict(zip("lwh", (float(v) for v in gt_all[:, 3:6].std(0)))),
        "pred_size_std": dict(zip("lwh", (float(v) for v in det_m[:, 3:6].std(0)))),
    }


def report_folders(gt_dir: str | Path, det_dir: str | Path, split_file: str | Path | None = None,
                   cls: str = "Car", **kwargs) -> dict:
    """:func:`heading_size_report` plus the KITTI 3D AP of a label folder and a result folder."""
    from parta2.eval.kitti import evaluate, read_folders

    inputs = read_folders(gt_dir, det_dir, split_file)
    out = heading_size_report(inputs.gt_annos, inputs.det_annos, cls, **kwargs)
    kitti = evaluate(inputs.gt_annos, inputs.det_annos, [cls])
    entry = next(v for k, v in kitti.items() if k.lower() == cls.lower())
    ap = entry["AP_R40"].get("3d")
    out["ap_3d_r40_moderate"] = None if ap is None else float(ap[1])
    out["frames"] = len(inputs.ids)
    return out
