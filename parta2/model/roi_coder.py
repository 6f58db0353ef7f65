"""Canonical transformation (paper §3.2) and the stage-II box residuals (paper §3.4).

Shape shorthand: N rows, each a (point or box, RoI) pair; every function is
row-aligned (row i of the output uses RoI i).

**Canonical frame of a RoI** (x, y, z, dx, dy, dz, heading), DESIGN.md §2: origin at
the RoI centre, X' along the heading, Y' to its left, Z' = +z::

    p~ = R(-heading) (p - centre)           (to_canonical)
    p  = R(heading) p~ + centre             (from_canonical)

A box goes to the canonical frame by moving its centre as a point and
subtracting the RoI heading from its own (``boxes_to_canonical``).

**Refinement targets** (``encode_refinement``, OpenPCDet ``ProposalTargetLayer`` +
``RoIHeadTemplate``): the GT box in the RoI's canonical frame, its relative heading
``theta_gt - theta_roi`` folded into ``[-pi/2, pi/2)`` — a box and its 180°-turned
copy are the same cuboid, so the GT heading is flipped by pi when the difference
exceeds pi/2 — then the residual coder (paper eq. eqn:reg_targets,
:class:`~parta2.geometry.coders.ResidualCoder`) against the *canonical anchor*: the
RoI moved to the origin with heading 0 (its sizes kept). The angle residual is the raw
difference (paper: "directly encoded as theta_gt - theta_r"), no sine.

``decode_refinement`` inverts it to LiDAR boxes; ``decode_canonical`` stops in the
canonical frame (for the corner loss).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from parta2.geometry import box_frame_to_points, limit_period, points_to_box_frame
from parta2.geometry.coders import ResidualCoder

__all__ = [
    "to_canonical",
    "from_canonical",
    "boxes_to_canonical",
    "boxes_from_canonical",
    "canonical_anchors",
    "encode_refinement",
    "decode_canonical",
    "decode_refinement",
]

_CODER = ResidualCoder()


def to_canonical(points: Tensor, rois: Tensor) -> Tensor:
    """LiDAR points (N, 3) -> canonical coordinates (N, 3) of row-aligned RoIs (N, 7)."""
    return points_to_box_frame(points, rois)


def from_canonical(points: Tensor, rois: Tensor) -> Tensor:
    """Canonical coordinates (N, 3) of RoIs (N, 7) -> LiDAR points (N, 3)."""
    return box_frame_to_points(points, rois)


def boxes_to_canonical(boxes: Tensor, rois: Tensor) -> Tensor:
    """LiDAR boxes (N, 7) -> boxes (N, 7) in the canonical frames of RoIs (N, 7).

    Heading: ``heading - roi_heading`` (raw, not wrapped).
    """
    return torch.cat([to_canonical(boxes[:, :3], rois), boxes[:, 3:6],
                      (boxes[:, 6] - rois[:, 6]).unsqueeze(1)], dim=1)


def boxes_from_canonical(boxes: Tensor, rois: Tensor) -> Tensor:
    """Inverse of :func:`boxes_to_canonical`: canonical boxes (N, 7) -> LiDAR boxes (N, 7)."""
    return torch.cat([from_canonical(boxes[:, :3], rois), boxes[:, 3:6],
                      (boxes[:, 6] + rois[:, 6]).unsqueeze(1)], dim=1)


def canonical_anchors(rois: Tensor) -> Tensor:
    """The RoIs as residual-coder anchors of their own frame: (0, 0, 0, dx, dy, dz, 0), (N, 7)."""
    anchors = torch.zeros_like(rois)
    anchors[:, 3:6] = rois[:, 3:6]
    return anchors


def encode_refinement(gt_boxes: Tensor, rois: Tensor) -> Tensor:
    """Residual targets (N, 7) of GT boxes (N, 7) w.r.t. row-aligned RoIs (N, 7).

    ``ResidualCoder.encode(gt~, anchor~)`` with gt~ the canonical GT box, its heading
    folded into [-pi/2, pi/2) (the flip of the module docstring), and anchor~ =
    :func:`canonical_anchors`.
    """
    gt = boxes_to_canonical(gt_boxes, rois)
    gt[:, 6] = limit_period(gt[:, 6], offset=0.5, period=math.pi)  # flip trick
    return _CODER.encode(gt, canonical_anchors(rois))


def decode_canonical(deltas: Tensor, rois: Tensor) -> Tensor:
    """Residuals (N, 7) on RoIs (N, 7) -> boxes (N, 7) in the RoIs' canonical frames."""
    return _CODER.decode(deltas, canonical_anchors(rois))


def decode_refinement(deltas: Tensor, rois: Tensor, wrap_heading: bool = True) -> Tensor:
    """Residuals (N, 7) on RoIs (N, 7) -> refined LiDAR boxes (N, 7), heading wrapped into
    [-pi, pi) (or, ``wrap_heading=False``, ``roi heading + residual`` as OpenPCDet)."""
    boxes = boxes_from_canonical(decode_canonical(deltas, rois), rois)
    if not wrap_heading:
        return boxes
    return torch.cat([boxes[:, :6], limit_period(boxes[:, 6:7])], dim=1)
