"""Rotated BEV NMS against the textbook greedy loop over a full (shapely) IoU matrix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from parta2.geometry import nms as nms_module
from parta2.geometry import nms_bev, nms_bev_multiclass
from tests.geometry.conftest import shapely_iou_pairwise


def clustered(rng: np.random.Generator, n: int, objects: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Proposals jittered around a few objects (as an RPN emits them), with scores."""
    centres = np.column_stack(
        [
            rng.uniform(0, 40, objects), rng.uniform(-20, 20, objects), np.full(objects, -1.0),
            np.full(objects, 3.9), np.full(objects, 1.6), np.full(objects, 1.56),
            rng.uniform(-math.pi, math.pi, objects),
        ]
    )  # fmt: skip
    b = centres[rng.integers(0, objects, n)].copy()
    b[:, :2] += rng.normal(0, 0.4, (n, 2))
    b[:, 3:6] *= 1 + 0.05 * rng.normal(size=(n, 3))
    b[:, 6] += rng.normal(0, 0.15, n)
    return b, rng.random(n)


def reference_nms(boxes, scores, thr, pre_max=None, post_max=None, labels=None, iou_full=None):
    """Textbook greedy NMS; ``iou_full`` (N, N) may be passed to reuse the shapely matrix."""
    order = np.argsort(-scores, kind="stable")
    if pre_max is not None:
        order = order[:pre_max]
    if iou_full is None:
        iou_full = shapely_iou_pairwise(boxes, boxes)
    iou = iou_full[np.ix_(order, order)]
    if labels is not None:
        lab = labels[order]
        iou = np.where(lab[:, None] == lab[None, :], iou, 0.0)
    thr = np.broadcast_to(np.asarray(thr, dtype=np.float64), scores.shape)[order]
    removed = np.zeros(len(order), bool)
    keep = []
    for i in range(len(order)):
        if post_max is not None and len(keep) >= post_max:
            break
        if removed[i]:
            continue
        keep.append(order[i])
        removed |= iou[i] > thr
    return keep


@pytest.mark.parametrize("thr", [0.01, 0.3, 0.7, 0.85])
def test_matches_reference(thr, monkeypatch):
    monkeypatch.setattr(nms_module, "_BLOCK", 64)  # several blocks on a small input
    rng = np.random.default_rng(int(thr * 100))
    b, s = clustered(rng, 300)
    got = nms_bev(torch.tensor(b), torch.tensor(s), thr)
    assert got.dtype == torch.int64
    assert got.tolist() == reference_nms(b, s, thr)


def test_pre_and_post_max(device):
    rng = np.random.default_rng(7)
    b, s = clustered(rng, 400)
    tb, ts = torch.tensor(b, device=device), torch.tensor(s, device=device)
    iou_full = shapely_iou_pairwise(b, b)
    for pre, post in ((100, None), (None, 20), (250, 10), (0, None), (None, 0)):
        got = nms_bev(tb, ts, 0.5, pre_max=pre, post_max=post)
        assert got.device.type == device
        assert got.tolist() == reference_nms(b, s, 0.5, pre, post, iou_full=iou_full)
    got = nms_bev(tb.float(), ts.float(), 0.5)
    assert torch.all(ts[got][:-1] >= ts[got][1:])  # descending score


def test_hand_cases():
    base = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.4]
    boxes = torch.tensor(
        [
            base,
            base,  # identical, lower score: suppressed
            [8.0 * math.cos(0.4), 8.0 * math.sin(0.4), 0, 4, 2, 1.5, 0.4],  # far away
            [4.0 * math.cos(0.4), 4.0 * math.sin(0.4), 0, 4, 2, 1.5, 0.4],  # shares an edge: IoU 0
        ]
    )
    scores = torch.tensor([0.9, 0.8, 0.7, 0.95])
    assert nms_bev(boxes, scores, 0.01).tolist() == [3, 0, 2]
    # ties keep the lower index first
    assert nms_bev(boxes[:2], torch.tensor([0.5, 0.5]), 0.5).tolist() == [0]
    assert nms_bev(torch.zeros(0, 7), torch.zeros(0), 0.5).tolist() == []
    # zero-area boxes never suppress (IoU 0)
    flat = torch.tensor([[0.0, 0, 0, 0, 0, 1, 0]] * 3)
    assert nms_bev(flat, torch.tensor([0.3, 0.2, 0.1]), 0.1).tolist() == [0, 1, 2]


def test_multiclass_matches_reference():
    rng = np.random.default_rng(3)
    b, s = clustered(rng, 250, objects=5)
    labels = rng.integers(1, 4, 250)
    iou_full = shapely_iou_pairwise(b, b)
    got = nms_bev_multiclass(torch.tensor(b), torch.tensor(s), torch.tensor(labels), 0.3)
    assert got.tolist() == reference_nms(b, s, 0.3, labels=labels, iou_full=iou_full)
    per_class = np.array([0.0, 0.2, 0.5, 0.8])[labels]
    got = nms_bev_multiclass(
        torch.tensor(b), torch.tensor(s), torch.tensor(labels), torch.tensor(per_class), post_max=30
    )
    assert got.tolist() == reference_nms(b, s, per_class, post_max=30, labels=labels, iou_full=iou_full)
    # far-away scene coordinates do not break the offset trick
    far = b.copy()
    far[:, 0] += 1000.0
    got = nms_bev_multiclass(torch.tensor(far), torch.tensor(s), torch.tensor(labels), 0.3)
    assert got.tolist() == reference_nms(b, s, 0.3, labels=labels, iou_full=iou_full)


def test_bad_input():
    b = torch.ones(4, 7)
    with pytest.raises(ValueError, match=r"nms_bev: argument 'boxes' must be \(N,7\)"):
        nms_bev(torch.ones(4, 5), torch.ones(4), 0.5)
    with pytest.raises(ValueError, match="argument 'scores'"):
        nms_bev(b, torch.ones(3), 0.5)
    with pytest.raises(ValueError, match="argument 'scores' contains non-finite"):
        nms_bev(b, torch.tensor([1.0, float("nan"), 0, 0]), 0.5)
    with pytest.raises(ValueError, match="argument 'post_max'"):
        nms_bev(b, torch.ones(4), 0.5, post_max=-1)
    with pytest.raises(ValueError, match="argument 'labels'"):
        nms_bev_multiclass(b, torch.ones(4), torch.ones(4), 0.5)
