"""points_in_boxes / points_in_boxes_mask against a brute-force loop; faces count as inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from parta2.geometry import POINT_IN_BOX_EPS, points_in_boxes, points_in_boxes_mask
from tests.geometry.conftest import random_boxes


def brute_mask(points: np.ndarray, boxes: np.ndarray, eps: float = POINT_IN_BOX_EPS) -> np.ndarray:
    mask = np.zeros((len(boxes), len(points)), bool)
    for j, (x, y, z, dx, dy, dz, h) in enumerate(boxes):
        for i, (px, py, pz) in enumerate(points[:, :3]):
            lx = (px - x) * math.cos(h) + (py - y) * math.sin(h)
            ly = -(px - x) * math.sin(h) + (py - y) * math.cos(h)
            mask[j, i] = abs(lx) <= dx / 2 + eps and abs(ly) <= dy / 2 + eps and abs(pz - z) <= dz / 2 + eps
    return mask


def test_matches_brute_force(device):
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 12, spread=3)
    pts = np.column_stack([rng.uniform(-5, 5, (600, 2)), rng.uniform(-3, 3, 600), rng.random(600)])
    ref = brute_mask(pts, boxes)
    assert ref.sum() > 50
    tp, tb = torch.tensor(pts, device=device), torch.tensor(boxes, device=device)
    mask = points_in_boxes_mask(tp, tb)
    assert mask.shape == (12, 600) and mask.dtype == torch.bool and mask.device.type == device
    np.testing.assert_array_equal(mask.cpu().numpy(), ref)
    first = points_in_boxes(tp, tb).cpu().numpy()
    expected = np.where(ref.any(0), ref.argmax(0), -1)
    np.testing.assert_array_equal(first, expected)
    # float32 agrees too (points well away from faces)
    m32 = points_in_boxes_mask(tp.float(), tb.float()).cpu().numpy()
    assert (m32 != ref).sum() <= 2


def test_points_on_faces_and_corners_are_inside():
    boxes = np.array([[10.0, -20.0, -1.0, 4.0, 1.6, 1.5, 0.7], [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, -2.5]])
    signs = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    for j, b in enumerate(boxes):
        local = signs * b[3:6] / 2  # corners, edge midpoints, face centres, centre
        for scale, inside in ((1.0, True), (1 + 1e-3, False)):
            loc = local * scale
            c, s = math.cos(b[6]), math.sin(b[6])
            pts = np.column_stack(
                [b[0] + loc[:, 0] * c - loc[:, 1] * s, b[1] + loc[:, 0] * s + loc[:, 1] * c, b[2] + loc[:, 2]]
            )
            for dtype in (torch.float64, torch.float32):
                got = points_in_boxes(torch.tensor(pts, dtype=dtype), torch.tensor(b[None], dtype=dtype))
                if inside:
                    assert torch.all(got == 0), (j, dtype)
                else:  # only the centre (all signs 0) stays inside when scaled
                    assert (got == 0).sum() == 1


def test_first_box_wins_and_empty_inputs(device):
    boxes = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0], [0.5, 0, 0, 2, 2, 2, 0.3]], device=device)
    pts = torch.tensor([[0.0, 0, 0], [1.4, 0, 0], [5, 5, 5]], device=device)
    assert points_in_boxes(pts, boxes).tolist() == [0, 1, -1]
    assert points_in_boxes(pts, boxes[:0]).tolist() == [-1, -1, -1]
    assert points_in_boxes_mask(pts, boxes[:0]).shape == (0, 3)
    assert points_in_boxes(pts[:0], boxes).shape == (0,)
    assert points_in_boxes_mask(pts[:0], boxes).shape == (2, 0)
    # extra point channels are ignored
    assert points_in_boxes(torch.cat([pts, torch.ones(3, 2, device=device)], 1), boxes).tolist() == [0, 1, -1]


def test_bad_input():
    boxes = torch.ones(2, 7)
    with pytest.raises(ValueError, match=r"points_in_boxes: argument 'points' must be \(N,3\), got \(4,2\)"):
        points_in_boxes(torch.ones(4, 2), boxes)
    with pytest.raises(ValueError, match=r"argument 'boxes' must be \(N,7\)"):
        points_in_boxes_mask(torch.ones(4, 3), torch.ones(2, 8))
    with pytest.raises(ValueError, match="argument 'points' contains non-finite"):
        points_in_boxes(torch.tensor([[0.0, float("nan"), 0]]), boxes)
