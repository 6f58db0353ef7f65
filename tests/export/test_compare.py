"""parta2.export.compare: box-for-box matching of an exported run against eager."""

from __future__ import annotations

import torch

from parta2.export.compare import box_counts, matched_boxes, same_detections
from parta2.structures import Detections


def _dets(n: int = 4) -> Detections:
    g = torch.Generator().manual_seed(0)
    boxes = torch.cat([torch.arange(n).float()[:, None] * 10 + torch.rand(n, 3, generator=g),
                       1 + torch.rand(n, 3, generator=g), torch.rand(n, 1, generator=g)], 1)
    return Detections(boxes=boxes, scores=torch.linspace(0.9, 0.3, n),
                      labels=torch.tensor([1, 2, 1, 3][:n]), names=["Car", "Pedestrian", "Cyclist"])


def test_identical_and_reordered_runs_match_every_box():
    d = _dets()
    assert matched_boxes(d, d.boxes, d.scores, d.labels) == 4
    perm = torch.tensor([2, 0, 3, 1])
    assert same_detections(d, d.boxes[perm].numpy(), d.scores[perm].numpy(), d.labels[perm].numpy())


def test_each_criterion_can_fail_one_box():
    d = _dets()
    moved = d.boxes.clone()
    moved[1, 0] += 0.05  # 5 cm: IoU well below 0.999
    assert matched_boxes(d, moved, d.scores, d.labels) == 3
    scores = d.scores.clone()
    scores[2] += 2e-4
    assert matched_boxes(d, d.boxes, scores, d.labels) == 3
    labels = d.labels.clone()
    labels[0] = 2
    assert matched_boxes(d, d.boxes, d.scores, labels) == 3
    assert not same_detections(d, moved, d.scores, d.labels)


def test_counts_and_empty_sets():
    d = _dets()
    assert not same_detections(d, d.boxes[:3], d.scores[:3], d.labels[:3])
    assert matched_boxes(d, d.boxes[:3], d.scores[:3], d.labels[:3]) == 3
    dup = torch.cat([d.boxes[:1], d.boxes[:1]])  # one output box cannot match two eager boxes
    two = Detections(boxes=dup, scores=d.scores[:1].repeat(2), labels=d.labels[:1].repeat(2),
                     names=d.names)
    assert matched_boxes(two, d.boxes[:1], d.scores[:1], d.labels[:1]) == 1
    empty = Detections(boxes=torch.zeros(0, 7), scores=torch.zeros(0),
                       labels=torch.zeros(0, dtype=torch.long), names=d.names)
    assert same_detections(empty, torch.zeros(0, 7), torch.zeros(0), torch.zeros(0))
    assert matched_boxes(empty, d.boxes, d.scores, d.labels) == 0


def test_box_counts_gives_matched_and_the_larger_count():
    d = _dets()
    assert box_counts(d, d.boxes[:3], d.scores[:3], d.labels[:3]) == (3, 4)
    assert box_counts(d, d.boxes, d.scores, d.labels) == (4, 4)


def test_a_degenerate_box_matches_within_the_absolute_tolerance():
    # a random-weight model's box, 0.18 m x 296 m: two runtimes' float32 rounding put its short
    # side 2e-4 m apart, an IoU of 0.9988 (under 0.999) but equal to 1e-3 m
    box = torch.tensor([[5.5861, -2.8047, -1.1769, 0.1834, 296.2156, 20.9476, -1.1661]])
    d = Detections(boxes=box, scores=torch.tensor([0.48]), labels=torch.tensor([2]),
                   names=["Car", "Pedestrian", "Cyclist"])
    other = box.clone()
    other[0, 3] += 2e-4
    other[0, 6] += 2 * torch.pi - 1e-5  # the same heading, one turn on
    assert matched_boxes(d, other, d.scores, d.labels) == 1
    assert matched_boxes(d, other, d.scores, d.labels, box_tol=1e-4) == 0  # IoU alone: no
    other[0, 0] += 0.01  # 1 cm off along x: beyond the tolerance, and the IoU is lower still
    assert matched_boxes(d, other, d.scores, d.labels) == 0
