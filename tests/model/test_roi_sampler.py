"""Stage-II RoI sampling on hand-built IoUs and boxes (parta2.model.roi_sampler)."""

from __future__ import annotations

import pytest
import torch

from parta2.model.config import RoIHeadConfig
from parta2.model.roi_sampler import (
    iou_soft_labels,
    jitter_boxes,
    match_rois,
    sample_rois,
    sample_rois_for_batch,
    score_targets,
)
from parta2.structures import Proposals


def _ious(n_fg: int, n_hard: int, n_easy: int) -> torch.Tensor:
    """fg in [0.55, 1], hard in [0.1, 0.55), easy in [0, 0.1), shuffled."""
    g = torch.Generator().manual_seed(0)
    fg = 0.55 + 0.45 * torch.rand(n_fg, generator=g)
    hard = 0.1 + 0.449 * torch.rand(n_hard, generator=g)
    easy = 0.099 * torch.rand(n_easy, generator=g)
    iou = torch.cat([fg, hard, easy])
    return iou[torch.randperm(iou.numel(), generator=g)]


def _kinds(iou: torch.Tensor, idx: torch.Tensor) -> tuple[int, int, int]:
    v = iou[idx]
    return int((v >= 0.55).sum()), int(((v >= 0.1) & (v < 0.55)).sum()), int((v < 0.1).sum())


def test_few_foregrounds_all_taken_once_and_backgrounds_fill_80_20():
    iou = _ious(10, 50, 100)
    idx = sample_rois(iou, generator=torch.Generator().manual_seed(1))
    assert idx.shape == (128,)
    fg, hard, easy = _kinds(iou, idx)
    assert fg == 10  # every foreground, without replacement
    assert set(idx[iou[idx] >= 0.55].tolist()) == set(torch.nonzero(iou >= 0.55).squeeze(1).tolist())
    # background quota 118: min(int(118 * 0.8), 50 hard) = 50 hard, 68 easy
    assert (hard, easy) == (50, 68)


def test_many_foregrounds_capped_at_half():
    iou = _ious(100, 200, 200)
    idx = sample_rois(iou, generator=torch.Generator().manual_seed(2))
    fg, hard, easy = _kinds(iou, idx)
    assert fg == 64 and len(set(idx[:64].tolist())) == 64  # foregrounds first, distinct
    assert (hard, easy) == (int(64 * 0.8), 64 - int(64 * 0.8))


def test_only_foreground_fills_with_repeats():
    iou = _ious(5, 0, 0)
    idx = sample_rois(iou)
    assert idx.shape == (128,) and set(idx.tolist()) <= set(range(5))


def test_one_background_pool_empty_gives_all_from_the_other():
    iou = _ious(3, 0, 20)
    fg, hard, easy = _kinds(iou, sample_rois(iou))
    assert (fg, hard, easy) == (3, 0, 125)
    iou = _ious(3, 20, 0)
    assert _kinds(iou, sample_rois(iou)) == (3, 125, 0)


def test_thresholds_are_inclusive_below():
    iou = torch.tensor([0.55, 0.1, 0.0999])
    idx = sample_rois(iou, roi_per_image=4, fg_fraction=0.25, hard_bg_ratio=0.5)
    assert idx[0] == 0  # 0.55 is foreground
    assert (idx[1:] == 1).sum() == 1 and (idx[1:] == 2).sum() == 2  # 0.1 hard, 0.0999 easy


def test_no_roi_gives_empty_sample_and_generator_is_deterministic():
    assert sample_rois(torch.zeros(0)).shape == (0,)
    iou = _ious(20, 30, 40)
    a = sample_rois(iou, generator=torch.Generator().manual_seed(5))
    b = sample_rois(iou, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def _box(x, y=0.0, heading=0.0, l=4.0, w=2.0, h=1.5):
    return [x, y, 0.0, l, w, h, heading]


def test_match_rois_iou_and_class():
    gt = torch.tensor([_box(0.0), _box(10.0)])
    gt_labels = torch.tensor([1, 2])
    rois = torch.tensor([_box(0.0), _box(2.0), _box(10.0), _box(30.0)])
    labels = torch.tensor([1, 1, 1, 2])
    iou, idx = match_rois(rois, labels, gt, gt_labels, by_class=False)
    assert torch.allclose(iou, torch.tensor([1.0, 1 / 3, 1.0, 0.0]), atol=1e-6)
    assert idx[:3].tolist() == [0, 0, 1]
    iou, idx = match_rois(rois, labels, gt, gt_labels, by_class=True)
    # roi 2 is a class-1 RoI on the class-2 GT: no class-1 overlap; roi 3 (class 2) overlaps nothing
    assert torch.allclose(iou, torch.tensor([1.0, 1 / 3, 0.0, 0.0]), atol=1e-6)
    assert idx.tolist() == [0, 0, 0, 1]  # best of the candidates (all-zero IoU rows take the first)
    iou, idx = match_rois(rois, labels, gt[:0], gt_labels[:0])
    assert torch.equal(iou, torch.zeros(4)) and idx.tolist() == [-1] * 4


def test_class_without_gt_gets_no_match():
    gt, gt_labels = torch.tensor([_box(0.0)]), torch.tensor([1])
    iou, idx = match_rois(torch.tensor([_box(0.0)]), torch.tensor([3]), gt, gt_labels)
    assert float(iou[0]) == 0.0 and int(idx[0]) == -1


def test_soft_labels_are_paper_eq5():
    iou = torch.tensor([0.0, 0.2, 0.25, 0.3, 0.5, 0.7, 0.75, 0.9, 1.0])
    expect = torch.tensor([0.0, 0.0, 0.0, 0.1, 0.5, 0.9, 1.0, 1.0, 1.0])
    assert torch.allclose(iou_soft_labels(iou), expect, atol=1e-6)
    mid = torch.linspace(0.25, 0.75, 11)
    assert torch.allclose(iou_soft_labels(mid), 2 * mid - 0.5, atol=1e-6)
    cls = score_targets(torch.tensor([0.54, 0.55, 0.9]), RoIHeadConfig(score_type="cls"))
    assert cls.tolist() == [0.0, 1.0, 1.0]


def _proposals(per_frame: list[list[list[float]]], labels: list[list[int]], r: int = 6) -> Proposals:
    b = len(per_frame)
    rois, scores = torch.zeros(b, r, 7), torch.zeros(b, r)
    lab = torch.zeros(b, r, dtype=torch.int64)
    for i, (boxes, ls) in enumerate(zip(per_frame, labels)):
        if boxes:
            rois[i, : len(boxes)] = torch.tensor(boxes)
            lab[i, : len(boxes)] = torch.tensor(ls)
            scores[i, : len(boxes)] = 0.5
    return Proposals(rois, scores, lab)


def test_batch_sampling_frames_padding_and_targets():
    cfg = RoIHeadConfig(roi_per_image=16)
    props = _proposals([[_box(0.0), _box(2.0), _box(20.0)], [], [_box(5.0)]], [[1, 1, 1], [], [1]])
    gt = torch.zeros(3, 2, 7)
    gt_labels = torch.zeros(3, 2, dtype=torch.int64)
    gt[0, 0] = torch.tensor(_box(0.4))
    gt_labels[0, 0] = 1
    t = sample_rois_for_batch(props, gt, gt_labels, cfg, torch.Generator().manual_seed(0))
    assert len(t) == 32  # frame 1 has no RoI and no GT: no sample
    assert t.batch_idx.tolist() == [0] * 16 + [2] * 16
    f0 = t.batch_idx == 0
    assert bool(t.fg[f0].any()) and not bool(t.fg[~f0].any())
    # matched GT of a foreground is the GT box; of an unmatched RoI the RoI itself
    assert torch.allclose(t.gt_boxes[t.fg], gt[0, 0].expand(int(t.fg.sum()), 7))
    assert torch.equal(t.gt_boxes[~f0], t.rois[~f0])
    assert torch.allclose(t.score_labels, iou_soft_labels(t.iou))
    assert int(t.num_fg) == int(t.fg.sum())


def test_gt_boxes_become_rois_when_asked():
    props = _proposals([[]], [[]])
    gt = torch.tensor([[_box(3.0, heading=0.4)]])
    gt_labels = torch.tensor([[2]])
    t = sample_rois_for_batch(props, gt, gt_labels, RoIHeadConfig(roi_per_image=8))
    assert len(t) == 0
    t = sample_rois_for_batch(props, gt, gt_labels, RoIHeadConfig(roi_per_image=8, add_gt_rois=True))
    assert len(t) == 8 and bool(t.fg.all())
    assert torch.allclose(t.iou, torch.ones(8)) and t.roi_labels.tolist() == [2] * 8


@pytest.mark.parametrize("bad", [dict(pool_size=(7, 7, 7)), dict(score_iou_lo=0.8),
                                 dict(pool_extra_width=(0.5, -0.1, 0.0)),
                                 dict(pool_extra_width=(0.5, 0.5))])
def test_config_rejects_inconsistent_settings(bad):
    with pytest.raises(ValueError):
        RoIHeadConfig(**bad)
    if "pool_size" in bad:
        RoIHeadConfig(pool_size=(7, 7, 7), downsample=False)  # fine without down-sampling


def test_jittered_gt_rois_give_positives_of_spread_iou():
    props = _proposals([[]], [[]])
    gt = torch.tensor([[_box(3.0, heading=0.4), _box(-4.0, heading=-1.0)]])
    gt_labels = torch.tensor([[1, 1]])
    cfg = RoIHeadConfig(roi_per_image=32, jittered_gt_rois=20)
    gen = torch.Generator().manual_seed(0)
    t = sample_rois_for_batch(props, gt, gt_labels, cfg, generator=gen)
    assert len(t) == 32 and int(t.fg.sum()) >= 8
    assert 0.0 < float(t.iou.min()) and float(t.iou.max()) < 1.0  # none is the GT itself
    assert float(t.iou.max() - t.iou.min()) > 0.2  # IoUs of every kind for the score branch
    again = sample_rois_for_batch(props, gt, gt_labels, cfg, generator=torch.Generator().manual_seed(0))
    assert torch.equal(t.rois, again.rois)  # the generator decides


def test_jitter_boxes_statistics():
    box = torch.tensor([[10.0, -2.0, -1.0, 4.0, 2.0, 1.5, 0.3]])
    j = jitter_boxes(box, (0.1, 0.1, 0.15), 4000, torch.Generator().manual_seed(1))
    assert j.shape == (4000, 7)
    torch.testing.assert_close(j[:, :3].std(0), torch.tensor([0.4, 0.2, 0.15]), rtol=0.08, atol=0)
    torch.testing.assert_close(torch.log(j[:, 3:6] / box[:, 3:6]).std(0),
                               torch.full((3,), 0.1), rtol=0.08, atol=0)
    assert abs(float((j[:, 6] - 0.3).std()) - 0.15) < 0.012
    assert bool((j[:, 3:6] > 0).all())
    with pytest.raises(ValueError):
        RoIHeadConfig(jittered_gt_rois=-1)
