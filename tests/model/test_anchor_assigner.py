"""Anchor matching against a brute-force loop (the rule of parta2.model.anchor_assigner)."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from parta2.geometry import iou_bev_axis_aligned
from parta2.model.anchor_assigner import BACKGROUND, IGNORE, assign_anchor_targets, match_anchors
from parta2.model.anchors import generate_anchors
from parta2.model.config import AnchorClassConfig


def match_reference(iou: torch.Tensor, hi: float, lo: float, force: bool) -> list[int]:
    """The matching rule written as plain loops over anchors and GT boxes."""
    n, g = iou.shape
    if g == 0:
        return [BACKGROUND] * n
    out = []
    for i in range(n):
        best, arg = -1.0, -1
        for j in range(g):
            if iou[i, j] > best:
                best, arg = float(iou[i, j]), j
        if best >= hi:
            out.append(arg)
        elif best < lo:
            out.append(BACKGROUND)
        else:
            out.append(IGNORE)
    if force:
        for j in range(g):
            col_best = max(float(iou[i, j]) for i in range(n))
            if col_best <= 0:
                continue
            for i in range(n):
                if float(iou[i, j]) == col_best:
                    out[i] = int(torch.argmax(iou[i]))
    return out


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 12),
    g=st.integers(0, 4),
    seed=st.integers(0, 10_000),
    force=st.booleans(),
)
def test_match_anchors_matches_loop(n, g, seed, force):
    gen = torch.Generator().manual_seed(seed)
    iou = torch.rand(n, g, generator=gen)
    iou[iou < 0.3] = 0.0  # many zero overlaps, like real anchors
    got = match_anchors(iou, 0.6, 0.45, force).tolist()
    assert got == match_reference(iou, 0.6, 0.45, force)


def test_assign_targets_matches_bruteforce_iou_loop():
    classes = [
        AnchorClassConfig("Car", (3.9, 1.6, 1.56), -1.78, (0.0, math.pi / 2), 0.6, 0.45),
        AnchorClassConfig("Pedestrian", (0.8, 0.6, 1.73), -1.78, (0.0, math.pi / 2), 0.5, 0.35),
    ]
    pcr = (0.0, -6.4, -3.0, 12.8, 6.4, 1.0)
    anchors = generate_anchors((10, 10), pcr, classes)
    assert anchors.boxes.shape == (10 * 10 * 4, 7)
    gen = torch.Generator().manual_seed(0)
    gt = torch.tensor([
        [[4.0, 0.3, -1.0, 4.0, 1.7, 1.5, 0.1], [9.0, -3.0, -1.0, 3.8, 1.6, 1.5, 1.4],
         [2.0, 2.0, -0.9, 0.7, 0.6, 1.7, 0.5]],
        [[6.0, 1.0, -1.0, 4.2, 1.8, 1.5, -0.7], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
         [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]],
    ])
    gt[..., :2] += 0.05 * torch.randn(gt[..., :2].shape, generator=gen)
    gt_labels = torch.tensor([[1, 1, 2], [1, 0, 0]])
    thr = [(c.matched_threshold, c.unmatched_threshold) for c in classes]
    t = assign_anchor_targets(anchors.boxes, anchors.labels, gt, gt_labels, thr, "axis_aligned", True)

    # brute force: per frame, per anchor, IoU with every same-class GT box one at a time
    for b in range(2):
        for k in (1, 2):
            rows = torch.nonzero(anchors.labels == k).squeeze(1)
            gts = gt[b][gt_labels[b] == k]
            iou = torch.zeros(rows.numel(), gts.shape[0])
            for i, r in enumerate(rows.tolist()):
                for j in range(gts.shape[0]):
                    iou[i, j] = iou_bev_axis_aligned(anchors.boxes[r : r + 1], gts[j : j + 1])[0, 0]
            ref = match_reference(iou, *thr[k - 1], True)
            for i, r in enumerate(rows.tolist()):
                want = ref[i]
                got = int(t.labels[b, r])
                if want >= 0:
                    assert got == k
                    assert torch.equal(t.gt_boxes[b, r], gts[want])
                elif want == BACKGROUND:
                    assert got == 0
                else:
                    assert got == -1
    # every real car has at least one positive anchor (forced best match)
    assert int((t.labels[1] == 1).sum()) >= 1
    assert int((t.labels[0] == 2).sum()) >= 1


def test_no_gt_all_background():
    classes = [AnchorClassConfig("Car", (3.9, 1.6, 1.56))]
    anchors = generate_anchors((4, 4), (0.0, -4.0, -3.0, 8.0, 4.0, 1.0), classes)
    t = assign_anchor_targets(anchors.boxes, anchors.labels, torch.zeros(1, 0, 7),
                              torch.zeros(1, 0, dtype=torch.int64), [(0.6, 0.45)])
    assert t.labels.shape == (1, 32) and int(t.labels.abs().sum()) == 0


def test_anchor_layout_and_centres():
    classes = [AnchorClassConfig("Car", (3.9, 1.6, 1.56), -1.78, (0.0, math.pi / 2)),
               AnchorClassConfig("Cyclist", (1.76, 0.6, 1.73), -1.6, (0.0, math.pi / 2))]
    a = generate_anchors((2, 3), (0.0, -2.0, -3.0, 6.0, 2.0, 1.0), classes)
    boxes = a.boxes.view(2, 3, 4, 7)  # (y, x, a)
    assert torch.allclose(boxes[0, 0, 0, :2], torch.tensor([1.0, -1.0]))
    assert torch.allclose(boxes[1, 2, 3, :2], torch.tensor([5.0, 1.0]))
    assert a.labels.view(2, 3, 4)[0, 0].tolist() == [1, 1, 2, 2]
    assert torch.allclose(boxes[0, 0, 1, 6], torch.tensor(math.pi / 2))
    assert torch.allclose(boxes[0, 0, 2, 2], torch.tensor(-1.6 + 1.73 / 2))
