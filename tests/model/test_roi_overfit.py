"""Overfit: the whole detector (stage I + stage II) learns one synthetic frame.

One frame of the synthetic LiDAR world (``simulate_frame`` seed 10, two cars),
cropped to x [0, 19.2], y [-9.6, 9.6] m at 0.1 m voxels, its ground returns thinned
to 10 % and the points of non-target objects (buildings, poles, ...) dropped, so
that a step fits a CPU. The detector is the small synthetic config (paper
architecture) with a CPU-sized stage II: 32 sampled RoIs per frame, the GT boxes added
to the RoI set (``add_gt_rois``: positives from the first step), one shared FC of 256,
and 10^3 RoI pooling (paper Table 3's range; the 14^3 default took Part-A²-free 80
iterations and 234 s here, 10^3 70 iterations and 161 s on an AMD EPYC Zen 2). It is trained end to end with Adam until, in eval mode,

* every visible car (>= 50 points in its box) has a ``Car`` detection with 3D IoU >= 0.7,
* stage I alone finds them: the stage-I proposals (test settings: NMS, at most 100)
  recall every visible car at 3D IoU >= 0.5,
* and stage II improves the boxes: over the stage-I candidate boxes that are
  foreground for a car (3D IoU >= 0.55; the best-scored 256), the mean IoU of the
  stage-II refined boxes is higher than that of the candidates themselves — or, once
  the candidates are already tight (mean IoU >= 0.9, which Part-A²-free's one box per
  point reaches on one frame), within 0.01 of it: there is nothing left to refine, and
  where the trajectory lands (with 14^3 pooling 0.918 vs 0.924 at iteration 80 on an AMD
  EPYC Zen 2, above it on the Intel machine) depends on the CPU's float rounding,

checked every 5 iterations from the 20th, within 100 iterations (about 2 s (anchor)
and 3-4 s (free) per iteration on the shared 2-core machine, so this is a ``slow``
test of a minute or two).

``test_stage_two_learns_to_refine_jittered_rois`` isolates stage II: on the same
frame, with stage I frozen (untrained), it is trained on freshly jittered copies of
the GT cars as RoIs and must improve the 3D IoU of a held-out jittered set — the
pooled geometry, the canonical frame and the residual targets agree.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from model_testkit import CLASSES, CONFIGS, data_config, simulated_frame

from parta2.config import from_dict, load_yaml
from parta2.data.pipeline import box_owner, collate
from parta2.geometry import iou_3d, iou_3d_aligned
from parta2.model.builder import build_model
from parta2.model.config import ModelConfig
from parta2.model.roi_coder import decode_refinement
from parta2.model.roi_losses import roi_losses
from parta2.model.roi_sampler import RoITargets

RANGE = (0.0, -9.6, -3.0, 19.2, 9.6, 1.0)
MAX_ITERS = {"anchor": 100, "free": 100}
MIN_ITERS = 20
CHECK_EVERY = 5
LR = 3e-3
VISIBLE_POINTS = 50
CPU_STAGE_TWO = {"roi_per_image": 32, "shared_fc": [256], "add_gt_rois": True,
                 "pool_size": [10, 10, 10]}
TIGHT, TIGHT_SLACK = 0.9, 0.01  # candidates this tight need only be kept (module docstring)


def overfit_frame():
    frame = simulated_frame(seed=10, point_cloud_range=RANGE, ground_keep=0.1)
    near = box_owner(frame.points, frame.gt_boxes + np.array([0, 0, 0, 1, 1, 1, 0], np.float32))
    frame.points = frame.points[(near >= 0) | (frame.points[:, 2] < -1.5)]  # objects + ground
    return frame


def refinement_gain(model, batch, cars: torch.Tensor) -> tuple[float, float, int]:
    """(mean IoU of the candidates, of their refined boxes, count) on foreground candidates."""
    s1 = model.forward_stage_one(batch)
    finite = torch.isfinite(s1.boxes).all(dim=1) & (s1.boxes[:, 3:6] > 0).all(dim=1)
    boxes, scores, labels = s1.boxes[finite], s1.scores[finite], s1.labels[finite]
    iou = iou_3d(boxes, cars).max(dim=1).values if len(boxes) else scores[:0]
    fg = torch.nonzero(iou >= 0.55).squeeze(1)
    fg = fg[torch.argsort(scores[fg], descending=True)[:256]]
    if fg.numel() == 0:
        return 0.0, 0.0, 0
    rois, labels = boxes[fg], labels[fg]
    pred = model.roi_head.predict(s1.points, rois, labels, torch.zeros_like(labels), 1)
    refined = decode_refinement(pred.box_deltas, rois)
    ok = torch.isfinite(refined).all(dim=1)
    after = torch.zeros_like(iou[fg])
    if bool(ok.any()):
        after[ok] = iou_3d(refined[ok], cars).max(dim=1).values
    return float(iou[fg].mean()), float(after.mean()), int(fg.numel())


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["anchor", "free"])
def test_detector_overfits_one_frame(variant):
    torch.manual_seed(0)
    frame = overfit_frame()
    cfg_data = data_config(RANGE)
    train_batch = collate([frame], cfg_data, training=True)
    eval_batch = collate([frame], cfg_data, training=False)
    owner = box_owner(frame.points, frame.gt_boxes)
    counts = np.bincount(owner[owner >= 0], minlength=len(frame.gt_boxes))
    visible = (frame.gt_labels == 1) & (counts >= VISIBLE_POINTS)
    assert int(visible.sum()) == 2
    cars = torch.from_numpy(frame.gt_boxes[visible])

    raw = load_yaml(CONFIGS / f"parta2_{variant}_synth_small.yaml")["model"]
    raw["roi_head"] = {**raw.get("roi_head", {}), **CPU_STAGE_TWO}
    model = build_model(from_dict(ModelConfig, raw), CLASSES)
    opt = torch.optim.Adam(model.parameters(), lr=LR)
    history, ok = [], False
    for it in range(1, MAX_ITERS[variant] + 1):
        model.train()
        losses = model(train_batch)
        opt.zero_grad()
        losses.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        if it < MIN_ITERS or it % CHECK_EVERY:
            continue
        model.eval()
        with torch.no_grad():
            det = model(eval_batch)[0]
            boxes = det.boxes[det.labels == 1]
            best = iou_3d(cars, boxes).max(dim=1).values if len(boxes) else torch.zeros(len(cars))
            props = det.proposals
            recall = (float((iou_3d(cars, props).max(dim=1).values >= 0.5).float().mean())
                      if len(props) else 0.0)
            before, after, n = refinement_gain(model, eval_batch, cars)
        history.append((it, round(float(losses.total.detach()), 2), best.numpy().round(2).tolist(),
                        recall, round(before, 3), round(after, 3), n))
        refines = after > before or (before >= TIGHT and after >= before - TIGHT_SLACK)
        ok = bool((best >= 0.7).all()) and recall == 1.0 and n > 0 and refines
        if ok:
            break
    print(f"{variant}: {history}")  # shown with -s / on failure
    assert ok, (f"(iter, loss, car IoUs, stage-I recall at 0.5, candidates' mean IoU, refined, "
                f"count): {history}")


def jittered(cars: torch.Tensor, per_car: int, seed: int) -> torch.Tensor:
    """RoIs around the cars: centre N(0, (0.3, 0.2, 0.1) m), sizes x N(1, 0.08), heading N(0, 0.1)."""
    g = torch.Generator().manual_seed(seed)
    rois = cars.repeat_interleave(per_car, 0).clone()
    rois[:, :3] += torch.randn(len(rois), 3, generator=g) * torch.tensor([0.3, 0.2, 0.1])
    rois[:, 3:6] *= 1 + 0.08 * torch.randn(len(rois), 3, generator=g)
    rois[:, 6] += 0.1 * torch.randn(len(rois), generator=g)
    return rois


def test_stage_two_learns_to_refine_jittered_rois():
    torch.manual_seed(0)
    frame = overfit_frame()
    batch = collate([frame], data_config(RANGE), training=False)
    cars = torch.from_numpy(frame.gt_boxes[frame.gt_labels == 1])
    raw = load_yaml(CONFIGS / "parta2_anchor_synth_small.yaml")["model"]
    raw["use_part_supervision"] = False  # pool canonical coordinates: geometry from the start
    raw["roi_head"] = {**raw.get("roi_head", {}), "shared_fc": [256]}
    model = build_model(from_dict(ModelConfig, raw), CLASSES).eval()
    with torch.no_grad():
        points = model.forward_stage_one(batch).points
    points = dataclasses.replace(points, features=points.features.detach())
    head = model.roi_head
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    per_car = 16
    gt = cars.repeat_interleave(per_car, 0)
    n = len(gt)
    labels, frame_idx = torch.ones(n, dtype=torch.int64), torch.zeros(n, dtype=torch.int64)
    head.train()
    for it in range(20):
        rois = jittered(cars, per_car, seed=it)
        iou = iou_3d_aligned(rois, gt)
        targets = RoITargets(rois, labels, torch.ones(n), frame_idx, gt, iou,
                             torch.ones(n, dtype=torch.bool), iou)
        pred = head.predict(points, rois, labels, frame_idx, 1)
        l_score, l_box, l_corner = roi_losses(pred.score_logits, pred.box_deltas, targets, head.cfg)
        opt.zero_grad()
        (l_score + l_box + l_corner).backward()
        opt.step()
    head.eval()
    held_out = jittered(cars, per_car, seed=999)
    with torch.no_grad():
        pred = head.predict(points, held_out, labels, frame_idx, 1)
    before = float(iou_3d_aligned(held_out, gt).mean())
    after = float(iou_3d_aligned(decode_refinement(pred.box_deltas, held_out), gt).mean())
    assert after > before + 0.03, (before, after)
