"""How many of an exported run's detections are the eager model's, box for box.

A box matches when its pair (one to one, by highest 3D IoU) has 3D IoU >= ``min_iou`` or
every parameter within ``box_tol + box_rtol * |value|`` (m; the heading within
``box_tol`` rad), a score within ``score_tol``
and the same label: the criterion the export tests and ``benchmarks/bench_export.py`` hold
every runtime to. The absolute tolerance is for degenerate boxes: float32 rounding is
relative to the numbers, so a random-weight model's 0.18 x 296 m box, which two runtimes
decode 1.1e-3 m apart in its 296 m side and ~2e-4 m in its 0.18 m side, has an IoU of
0.9988.
"""

from __future__ import annotations

import torch

from parta2.geometry import iou_3d, limit_period
from parta2.structures import Detections

__all__ = ["box_counts", "matched_boxes", "same_detections"]


def matched_boxes(ref: Detections, boxes, scores, labels, min_iou: float = 0.999,
                  score_tol: float = 1e-4, box_tol: float = 1e-3, box_rtol: float = 1e-5) -> int:
    """The number of ``ref``'s boxes that ``boxes`` (K, 7), ``scores`` (K,), ``labels`` (K,)
    (tensors or arrays, LiDAR frame) reproduce; each output box pairs with one ``ref`` box."""
    boxes = torch.as_tensor(boxes).double().reshape(-1, 7)
    scores = torch.as_tensor(scores).double().reshape(-1)
    labels = torch.as_tensor(labels).long().reshape(-1)
    if not len(ref.boxes) or not len(boxes):
        return 0
    ref_boxes = ref.boxes.double().cpu()
    iou = iou_3d(ref_boxes, boxes)  # (K_ref, K)
    used: set[int] = set()
    for i, j in enumerate(iou.argmax(1).tolist()):
        diff = ref_boxes[i] - boxes[j]
        diff[6] = limit_period(diff[6])
        bound = box_tol + box_rtol * torch.maximum(ref_boxes[i].abs(), boxes[j].abs())
        bound[6] = box_tol
        close = float(iou[i, j]) >= min_iou or bool((diff.abs() <= bound).all())
        if (j not in used and close and int(labels[j]) == int(ref.labels[i])
                and abs(float(scores[j]) - float(ref.scores[i])) <= score_tol):
            used.add(j)
    return len(used)


def same_detections(ref: Detections, boxes, scores, labels, **kw) -> bool:
    """Every box matches (:func:`matched_boxes`) and the counts are equal."""
    matched, larger = box_counts(ref, boxes, scores, labels, **kw)
    return matched == larger == len(ref.boxes)


def box_counts(ref: Detections, boxes, scores, labels, **kw) -> tuple[int, int]:
    """(matched boxes (:func:`matched_boxes`), the larger of the two counts): the run equals
    ``ref`` box for box when both are ``len(ref.boxes)``."""
    k = torch.as_tensor(scores).numel()
    return matched_boxes(ref, boxes, scores, labels, **kw), max(k, len(ref.boxes))
