"""The worked cases T1-T10, U1, U2 of shared/specs/kitti-eval.md §7, exactly (1e-4 AP)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from parta2.eval.kitti import evaluate
from parta2.eval.kitti_overlap import bev_iou_camera, image_overlap_aligned

TOL = 1e-4
METRICS_AOS = ("bbox", "bev", "3d", "aos")


def _check(result, r11, r40, difficulties=(0, 1, 2), keys=("Car", "Car@relaxed"),
           metrics=METRICS_AOS):
    for key in keys:
        for m in metrics:
            for d in difficulties:
                got11 = result[key]["AP_R11"][m][d]
                got40 = result[key]["AP_R40"][m][d]
                assert got11 == pytest.approx(r11, abs=TOL), (key, m, d, "R11")
                assert got40 == pytest.approx(r40, abs=TOL), (key, m, d, "R40")


def _with_extra_frame(ref, gts=(), dets=()):
    g, d = ref.d41()
    return g + [list(gts)], d + [list(dets)]


def test_d41_every_metric_is_100(ref):
    gts, dets = ref.d41()
    _check(evaluate(gts, dets, ["Car"]), 100.0, 100.0)


def test_d41_overlap_values():
    box = np.array([[0.0, 1.5, 20.0, 1.5, 1.6, 4.0, 0.0]])
    det = box.copy()
    det[0, 0] = 0.1
    from parta2.eval.kitti_overlap import box3d_overlap_aligned

    expected = 6.24 / 6.56
    assert box3d_overlap_aligned(det, box, "bev")[0] == pytest.approx(expected, abs=1e-12)
    assert box3d_overlap_aligned(det, box, "3d")[0] == pytest.approx(expected, abs=1e-12)


def test_t1_single_perfect_detection(ref):
    gts, dets = ref.d41()
    _check(evaluate(gts[:1], dets[:1], ["Car"]), 9.090909, 0.0)


@pytest.mark.parametrize("n, r40, r11", [(2, 2.5, 9.090909), (5, 10.0, 18.181818),
                                         (40, 97.5, 90.909091), (41, 100.0, 100.0)])
def test_t2_n_perfect_detections(ref, n, r40, r11):
    gts, dets = ref.d41()
    _check(evaluate(gts[:n], dets[:n], ["Car"]), r11, r40)


def test_t3_one_missed_gt(ref):
    gts, dets = _with_extra_frame(ref, gts=[ref.gt()])
    _check(evaluate(gts, dets, ["Car"]), 90.909091, 97.5)


def test_t4_fp_at_top(ref):
    gts, dets = _with_extra_frame(ref, dets=[ref.det(2.0)])
    _check(evaluate(gts, dets, ["Car"]), 97.619048, 97.619048)


def test_t5_fp_below_every_threshold(ref):
    gts, dets = _with_extra_frame(ref, dets=[ref.det(0.10)])
    _check(evaluate(gts, dets, ["Car"]), 100.0, 100.0)


def test_t6_fp_in_the_middle(ref):
    gts, dets = _with_extra_frame(ref, dets=[ref.det(0.795)])
    _check(evaluate(gts, dets, ["Car"]), 98.917749, 98.809524)


def _two_gt_frame(ref, tp1, fp, tp2):
    far = dict(bbox=(400, 100, 500, 200), loc=(8.0, 1.5, 20.0))
    gts = [[ref.gt(), ref.gt(**far)]]
    dets = [[ref.det(tp1), ref.det(fp, bbox=(700, 100, 800, 200), loc=(-8.0, 1.5, 20.0)),
             ref.det(tp2, bbox=far["bbox"], loc=(8.1, 1.5, 20.0))]]
    return gts, dets


def test_t7_tp_fp_tp(ref):
    gts, dets = _two_gt_frame(ref, 0.9, 0.8, 0.7)
    _check(evaluate(gts, dets, ["Car"]), 9.090909, 1.666667)


def test_t8_fp_tp_tp(ref):
    gts, dets = _two_gt_frame(ref, 0.8, 0.9, 0.7)
    _check(evaluate(gts, dets, ["Car"]), 6.060606, 1.666667)


def test_t9_small_missed_gt_only_counts_from_moderate(ref):
    gts, dets = _with_extra_frame(ref, gts=[ref.gt(bbox=(100, 100, 200, 130))])
    result = evaluate(gts, dets, ["Car"])
    _check(result, 100.0, 100.0, difficulties=(0,))
    _check(result, 90.909091, 97.5, difficulties=(1, 2))


def test_t10_small_fp_at_top(ref):
    gts, dets = _with_extra_frame(ref, dets=[ref.det(2.0, bbox=(100, 100, 200, 130))])
    result = evaluate(gts, dets, ["Car"])
    _check(result, 100.0, 100.0, difficulties=(0,))
    _check(result, 97.619048, 97.619048, difficulties=(1, 2))
    gts, dets = _with_extra_frame(ref, dets=[ref.det(2.0, bbox=(100, 100, 200, 120))])
    _check(evaluate(gts, dets, ["Car"]), 100.0, 100.0)


def test_u1_image_iou():
    assert image_overlap_aligned([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0] == pytest.approx(1 / 3)


def test_u2_bev_rotation_sign():
    a = [0.0, 10.0, 4.0, 1.0, math.pi / 4]
    b = [1.0, 9.0, 4.0, 1.0, math.pi / 4]
    expected = (4 - math.sqrt(2)) / (4 + math.sqrt(2))  # 0.4775923 (the spec rounds to 0.477591)
    assert expected == pytest.approx(0.477591, abs=2e-6)
    assert bev_iou_camera([a], [b])[0, 0] == pytest.approx(expected, abs=1e-12)
    # with the opposite rotation sign the offset (1, -1) is across the boxes: no overlap
    flipped_a = [0.0, 10.0, 4.0, 1.0, -math.pi / 4]
    flipped_b = [1.0, 9.0, 4.0, 1.0, -math.pi / 4]
    assert bev_iou_camera([flipped_a], [flipped_b])[0, 0] == 0.0


def test_u2_through_evaluate(ref):
    """The rotation sign inside evaluate(): the U2 pair is a BEV match at 0.25 but not 0.5."""
    ry = math.pi / 4
    gts = [[ref.gt(loc=(0.0, 1.5, 10.0), dims=(1.5, 1.0, 4.0), ry=ry)]]
    dets = [[ref.det(0.9, loc=(1.0, 1.5, 9.0), dims=(1.5, 1.0, 4.0), ry=ry)]]
    result = evaluate(gts, dets, ["Pedestrian", "Car"])
    # Car relaxed bev 0.5: 0.4776 is not enough; as Car, T1's single TP would give 9.09
    assert result["Car@relaxed"]["AP_R11"]["bev"] == [0.0, 0.0, 0.0]
    gts[0][0].type = dets[0][0].type = "Pedestrian"
    result = evaluate(gts, dets, ["Pedestrian"])
    assert result["Pedestrian@relaxed"]["AP_R11"]["bev"][0] == pytest.approx(100 / 11, abs=TOL)
    assert result["Pedestrian"]["AP_R11"]["bev"][0] == 0.0
