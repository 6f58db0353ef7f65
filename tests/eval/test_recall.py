"""Proposal recall (paper Table 5, tab:recall) and part-location error (Table 14, tab:merror) on hand-built cases."""

from __future__ import annotations

import math

import pytest
import torch

from parta2.eval.recall import (
    PartErrorAccumulator,
    RecallAccumulator,
    part_location_error,
    proposal_recall,
)


def _box(x, y, dx=4.0, dy=2.0, dz=1.5, h=0.0):
    return [x, y, 0.0, dx, dy, dz, h]


def test_recall_by_roi_count_and_threshold():
    gt = torch.tensor([_box(10, 0), _box(20, 5)])
    junk = [_box(-30 - 5 * i, 30) for i in range(9)]
    props = torch.tensor(junk[:3] + [_box(20.6, 5)] + junk[3:] + [_box(10, 0)])
    # proposal 3 overlaps GT1 with IoU (3.4/4.6) = 0.739; proposal 10 equals GT0
    res = proposal_recall([props], [gt], roi_counts=(3, 4, 10, 11, 300))
    assert res["num_gt"] == 2 and res["mean_proposals"] == 11
    r5, r7 = res["recall"]["0.5"], res["recall"]["0.7"]
    assert r5 == {"3": 0.0, "4": 50.0, "10": 50.0, "11": 100.0, "300": 100.0}
    assert r7 == r5
    tight = proposal_recall([props], [gt], roi_counts=(4,), iou_thresholds=(0.75,))
    assert tight["recall"]["0.75"]["4"] == 0.0


def test_recall_sorts_by_scores_and_handles_empty_frames():
    gt = torch.tensor([_box(10, 0)])
    props = torch.tensor([_box(-30, 0), _box(10, 0)])
    acc = RecallAccumulator(roi_counts=(1,))
    acc.add(props, gt, scores=torch.tensor([0.1, 0.9]))  # best first after sorting
    acc.add(torch.zeros(0, 7), gt)  # a frame without proposals misses its GT
    acc.add(props, torch.zeros(0, 7))  # a frame without GT counts nothing
    res = acc.result()
    assert res["num_gt"] == 2 and res["num_frames"] == 3
    assert res["recall"]["0.7"]["1"] == 50.0
    assert RecallAccumulator().result()["recall"]["0.5"]["10"] is None


def test_part_error_is_a_mean_over_objects():
    boxes = torch.tensor([_box(0, 0, 2, 2, 2), _box(10, 0, 2, 2, 2, h=0.5)])
    # object 0: 1 point at its centre; object 1: 3 points; 1 background point
    pts = torch.tensor([[0.0, 0, 0], [10, 0, 0], [10.2, 0.1, 0.3], [9.9, -0.2, -0.5], [50, 0, 0]])
    from parta2.geometry.coders import part_location_targets

    target = part_location_targets(pts[1:4], boxes[[1, 1, 1]])
    pred = torch.zeros(5, 3)
    pred[0] = torch.tensor([0.5 + 0.2, 0.5, 0.5])  # x error 0.2 on object 0
    pred[1:4] = target + torch.tensor([0.0, 0.1, 0.0])  # y error 0.1 on object 1
    pred[4] = 1.0  # background: ignored
    acc = PartErrorAccumulator()
    acc.add(pts, pred, boxes, difficulty=torch.tensor([0, 2]))
    res = acc.result()
    assert res["num_objects"] == 2
    assert res["x"] == pytest.approx(0.1) and res["y"] == pytest.approx(0.05)
    assert res["z"] == pytest.approx(0.0, abs=1e-7)
    assert res["by_difficulty"]["easy"]["num_objects"] == 1
    assert res["by_difficulty"]["easy"]["x"] == pytest.approx(0.2)
    assert res["by_difficulty"]["hard"]["num_objects"] == 2  # cumulative levels
    assert part_location_error([pts], [pred], [boxes])["mean"] == pytest.approx(0.05)
    assert PartErrorAccumulator().result()["mean"] is None
    # the axis frame scores predictions made in that frame: the same boxes turned round
    # by pi leave its targets, and so its error, unchanged
    turned = boxes.clone()
    turned[:, 6] += math.pi
    axis_pred = pred.clone()
    axis_pred[1:4] = part_location_targets(pts[1:4], boxes[[1, 1, 1]], frame="axis") + torch.tensor(
        [0.0, 0.1, 0.0])
    for b in (boxes, turned):
        got = part_location_error([pts], [axis_pred], [b], frame="axis")
        assert got["x"] == pytest.approx(0.1) and got["y"] == pytest.approx(0.05)
        assert got["z"] == pytest.approx(0.0, abs=1e-7)
