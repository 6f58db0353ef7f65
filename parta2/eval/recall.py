"""Stage-I diagnostics: proposal recall (paper Table 5, tab:recall) and part-location error
(Table 14, tab:merror).

Shape shorthand: R proposals of a frame (sorted by descending score), M GT
boxes of a frame, P stage-I points of a frame. Boxes are LiDAR boxes
(DESIGN.md §2).

**Proposal recall** (Table 5, tab:recall): for each number of RoIs n in
``ROI_COUNTS`` and each 3D IoU threshold t in ``IOU_THRESHOLDS``, the
fraction of GT boxes whose best 3D IoU with the frame's top-n proposals is
>= t. The paper reports the car class at moderate difficulty (GT boxes of
difficulty easy or moderate, as KITTI's "moderate" includes the easy ones)
with class-agnostic proposals; that is what the evaluation engine asks for.
A frame with fewer than n proposals uses all it has (the test proposal
layer keeps 100 by default: recall stops growing there).

**Part-location error** (Table 14, tab:merror): ``AbsError_u = 1/|G| sum_{i in G}
|pred_u(i) - target_u(i)|`` over the foreground points G of one GT object
(stage-I points inside its box; targets from
``parta2.geometry.coders.part_location_targets``), u in {x, y, z}; the
reported value is the mean over objects that have foreground points (also
per KITTI difficulty, cumulative as KITTI's levels are: "moderate" = easy +
moderate objects).

Both are accumulators (``add`` per frame, ``result`` at the end) so that a
split is streamed, never held in memory.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from parta2.geometry import iou_3d, points_in_boxes
from parta2.geometry.coders import part_location_targets

__all__ = [
    "ROI_COUNTS",
    "IOU_THRESHOLDS",
    "RecallAccumulator",
    "PartErrorAccumulator",
    "proposal_recall",
    "part_location_error",
]

ROI_COUNTS = (10, 20, 30, 40, 50, 100, 200, 300)  # paper Table 5 (tab:recall) rows
IOU_THRESHOLDS = (0.5, 0.7)  # paper Table 5 (tab:recall) columns
DIFFICULTY_NAMES = ("easy", "moderate", "hard")


class RecallAccumulator:
    """Streams frames; :meth:`result` gives recall per (IoU threshold, RoI count)."""

    def __init__(self, roi_counts: Sequence[int] = ROI_COUNTS,
                 iou_thresholds: Sequence[float] = IOU_THRESHOLDS) -> None:
        self.roi_counts = tuple(int(n) for n in roi_counts)
        self.iou_thresholds = tuple(float(t) for t in iou_thresholds)
        # hits[i, j]: GT boxes recalled at threshold i with the top roi_counts[j] proposals
        self.hits = torch.zeros(len(self.iou_thresholds), len(self.roi_counts), dtype=torch.int64)
        self.num_gt = 0
        self.num_frames = 0
        self.num_proposals = 0

    def add(self, proposals: Tensor, gt_boxes: Tensor, scores: Tensor | None = None) -> None:
        """One frame: ``proposals (R, 7)`` (sorted by descending score, or give ``scores (R,)``),
        ``gt_boxes (M, 7)`` — the GT boxes that count (class/difficulty filtered)."""
        self.num_frames += 1
        self.num_proposals += int(proposals.shape[0])
        m = int(gt_boxes.shape[0])
        if m == 0:
            return
        self.num_gt += m
        if proposals.shape[0] == 0:
            return
        if scores is not None:
            proposals = proposals[torch.argsort(scores, descending=True, stable=True)]
        top = proposals[: max(self.roi_counts)].double()
        iou = iou_3d(top, gt_boxes.to(top.device).double())  # (R', M)
        # best IoU of each GT within the first n proposals, for every n: running max over rows
        running = torch.cummax(iou, dim=0).values  # (R', M)
        rows = torch.tensor([min(n, top.shape[0]) - 1 for n in self.roi_counts])
        best = running[rows.to(running.device)]  # (len(roi_counts), M)
        thr = torch.tensor(self.iou_thresholds, dtype=best.dtype, device=best.device)
        self.hits += (best[None] >= thr[:, None, None]).sum(dim=2).cpu()

    def result(self) -> dict:
        """``{"num_gt", "num_frames", "mean_proposals", "recall": {"0.5": {"10": %, ...}, ...}}``
        (recall in percent; None without GT)."""
        recall = {}
        for i, t in enumerate(self.iou_thresholds):
            recall[f"{t:g}"] = {
                str(n): (100.0 * int(self.hits[i, j]) / self.num_gt if self.num_gt else None)
                for j, n in enumerate(self.roi_counts)
            }
        return {
            "num_gt": self.num_gt,
            "num_frames": self.num_frames,
            "mean_proposals": self.num_proposals / self.num_frames if self.num_frames else 0.0,
            "recall": recall,
        }


class PartErrorAccumulator:
    """Streams frames; :meth:`result` gives the mean per-object part-location error per axis.

    ``frame``: the frame of the predicted part locations, ``"box"`` or ``"axis"``
    (``point_head.part_frame``; the targets are computed in the same frame)."""

    def __init__(self, frame: str = "box") -> None:
        self.frame = frame
        self.errors: list[Tensor] = []  # (M_f, 3) per-object mean abs errors
        self.difficulty: list[Tensor] = []

    def add(self, point_coords: Tensor, part_locs: Tensor, gt_boxes: Tensor,
            difficulty: Tensor | None = None) -> None:
        """One frame: stage-I ``point_coords (P, 3)``, predicted ``part_locs (P, 3)`` in [0, 1],
        ``gt_boxes (M, 7)`` and optionally their KITTI ``difficulty (M,)``."""
        m = int(gt_boxes.shape[0])
        if m == 0 or point_coords.shape[0] == 0:
            return
        pts = point_coords[:, :3].double()
        boxes = gt_boxes.to(pts.device).double()
        owner = points_in_boxes(pts, boxes)  # (P,) first containing box or -1
        fg = owner >= 0
        if not bool(fg.any()):
            return
        idx = owner[fg]
        target = part_location_targets(pts[fg], boxes[idx], clamp=True, frame=self.frame)  # (G, 3)
        err = (part_locs[fg].double() - target).abs()
        sums = torch.zeros(m, 3, dtype=torch.float64, device=pts.device).index_add_(0, idx, err)
        counts = torch.bincount(idx, minlength=m)
        has = counts > 0
        self.errors.append((sums[has] / counts[has, None]).cpu())
        d = difficulty if difficulty is not None else torch.full((m,), -1, dtype=torch.int64)
        self.difficulty.append(torch.as_tensor(d).reshape(-1)[has.cpu()].cpu())

    def result(self) -> dict:
        """``{"num_objects", "x", "y", "z", "mean", "by_difficulty": {"easy": {...}, ...}}``
        (errors as fractions of the box size; None without objects)."""
        errors = torch.cat(self.errors) if self.errors else torch.zeros(0, 3, dtype=torch.float64)
        diff = torch.cat(self.difficulty) if self.difficulty else torch.zeros(0, dtype=torch.int64)

        def summary(e: Tensor) -> dict:
            if e.shape[0] == 0:
                return {"num_objects": 0, "x": None, "y": None, "z": None, "mean": None}
            m = e.mean(dim=0).tolist()
            return {"num_objects": int(e.shape[0]), "x": m[0], "y": m[1], "z": m[2],
                    "mean": float(e.mean())}

        out = summary(errors)
        # KITTI levels are cumulative: "moderate" counts easy and moderate objects
        out["by_difficulty"] = {name: summary(errors[(diff >= 0) & (diff <= i)])
                                for i, name in enumerate(DIFFICULTY_NAMES)}
        return out


def proposal_recall(proposals: Sequence[Tensor], gt_boxes: Sequence[Tensor],
                    roi_counts: Sequence[int] = ROI_COUNTS,
                    iou_thresholds: Sequence[float] = IOU_THRESHOLDS) -> dict:
    """Recall of per-frame proposal lists (each sorted by descending score); see the module doc."""
    acc = RecallAccumulator(roi_counts, iou_thresholds)
    for props, gt in zip(proposals, gt_boxes, strict=True):
        acc.add(props, gt)
    return acc.result()


def part_location_error(point_coords: Sequence[Tensor], part_locs: Sequence[Tensor],
                        gt_boxes: Sequence[Tensor], frame: str = "box") -> dict:
    """Part-location error over frames (lists aligned per frame); see the module doc."""
    acc = PartErrorAccumulator(frame)
    for pc, pl, gt in zip(point_coords, part_locs, gt_boxes, strict=True):
        acc.add(pc, pl, gt)
    return acc.result()
