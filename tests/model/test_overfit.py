"""Overfit: stage I alone learns one synthetic frame (recall of its cars at 3D IoU 0.5).

One frame of the synthetic LiDAR world (``parta2.data.synthetic.simulate_frame``),
cropped to the small test grid (x [0, 25.6], y [-12.8, 12.8] m at 0.1 m voxels;
a share of the ground returns dropped to keep it CPU-sized), is trained on
with Adam until the stage-I proposals (test settings: NMS, at most 100 per
frame) recall >= 90 % of its GT cars at 3D IoU 0.5, within a bounded number
of iterations. The recall is checked in eval mode (BatchNorm running
statistics), every few iterations.
"""

from __future__ import annotations

import pytest
import torch
from model_testkit import CLASSES, make_batch, model_config, simulated_frame

from parta2.geometry import iou_3d
from parta2.model.builder import build_model
from parta2.model.parta2 import PartA2

MAX_ITERS = {"anchor": 80, "free": 60}
CHECK_EVERY = 5
LR = 3e-3


def car_recall(model: PartA2, batch, iou_threshold: float = 0.5) -> float:
    model.eval()
    with torch.no_grad():
        det = model(batch)[0]
    gt = batch.gt_boxes[0][batch.gt_labels[0] == 1]
    if det.proposals.shape[0] == 0:
        return 0.0
    best = iou_3d(gt, det.proposals).max(dim=1).values
    return float((best >= iou_threshold).float().mean())


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_stage_one_overfits_one_frame(variant):
    torch.manual_seed(0)
    frame = simulated_frame(seed=1, ground_keep=0.15)
    assert int((frame.gt_labels == 1).sum()) >= 3
    train_batch = make_batch([frame], training=True)
    eval_batch = make_batch([frame], training=False)
    model = build_model(model_config(variant), CLASSES)
    opt = torch.optim.Adam(model.parameters(), lr=LR)
    recall, history = 0.0, []
    for it in range(1, MAX_ITERS[variant] + 1):
        model.train()
        losses = model(train_batch)
        opt.zero_grad()
        losses.total.backward()
        opt.step()
        if it % CHECK_EVERY == 0:
            recall = car_recall(model, eval_batch)
            history.append((it, round(float(losses.total.detach()), 3), recall))
            if recall >= 0.9:
                break
    print(f"{variant}: {history}")
    assert recall >= 0.9, f"recall {recall} after {it} iterations; (iter, loss, recall): {history}"
