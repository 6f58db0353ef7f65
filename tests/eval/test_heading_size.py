"""parta2.eval.heading_size on hand-built labels and detections."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.eval.heading_size import heading_size_report, match, report_folders


def _rows(boxes, scores=None):
    """KITTI value rows (N, 15) from camera boxes (N, 7) ``x, y, z, h, w, l, ry``."""
    boxes = np.asarray(boxes, float).reshape(-1, 7)
    v = np.zeros((len(boxes), 15))
    v[:, 3:7] = [100, 100, 200, 200]
    v[:, 7:10] = boxes[:, 3:6]
    v[:, 10:13] = boxes[:, :3]
    v[:, 13] = boxes[:, 6]
    v[:, 14] = np.nan if scores is None else scores
    return v


def _cars(rng, n):
    l = rng.normal(3.9, 0.4, n)
    w = rng.normal(1.6, 0.1, n)
    h = rng.normal(1.5, 0.13, n)
    x = np.arange(n) * 8.0 - 40.0
    return np.stack([x, np.full(n, 1.7), np.full(n, 20.0), h, w, l, rng.uniform(-3, 3, n)], 1)


def test_report_measures_heading_error_flips_and_size_spread():
    rng = np.random.default_rng(0)
    gt = _cars(rng, 40)
    det = gt.copy()
    det[:, 6] += rng.normal(0, 0.05, 40)  # small heading noise ...
    det[:4, 6] += np.pi  # ... and 4 boxes pointing backwards (same IoU)
    mean = gt[:, 3:6].mean(0)
    det[:, 3:6] = mean + 0.5 * (gt[:, 3:6] - mean)  # half the size spread
    det_far = det[:1].copy()
    det_far[:, 0] += 100.0  # matches nothing
    types = ["Car"] * 40
    r = heading_size_report([(types + ["Pedestrian"], _rows(np.vstack([gt, gt[:1]])))],
                            [(types + ["Car"], _rows(np.vstack([det, det_far]), np.ones(41)))])
    assert r["labels"] == 40 and r["matched"] == 40
    assert r["share_flipped"] == pytest.approx(0.1)
    assert 0.01 < r["median_heading_error"] < 0.06
    assert 0.01 < r["median_axis_error"] < 0.06  # the flipped ones fit the axis
    for k in "lwh":
        assert r["size_std_ratio"][k] == pytest.approx(0.5, rel=1e-6)


def test_flips_are_counted_by_how_the_car_is_seen():
    """Cars ahead of the sensor (camera z = 20 m, x = 0): heading along the line of sight
    (ry = -pi/2: facing +z) is end-on, across it (ry = 0) side-on."""
    gt = np.array([[0.0, 1.7, 20.0, 1.5, 1.6, 3.9, ry] for ry in
                   (-np.pi / 2, np.pi / 2, -np.pi / 4, 0.0, np.pi)])
    gt[:, 0] = [-20.0, -10.0, 0.0, 10.0, 20.0]  # apart; the line of sight moves with x
    sight = np.arctan2(gt[:, 2], gt[:, 0])  # in the (x, z) plane of the geometry boxes
    gt[:, 6] = -np.array([sight[0], sight[1] + np.pi, sight[2] + np.pi / 4, sight[3] + np.pi / 2,
                          sight[4] - np.pi / 2])  # end-on, end-on, oblique, side-on, side-on
    det = gt.copy()
    det[[0, 3], 6] += np.pi  # one end-on and one side-on car backwards
    types = ["Car"] * 5
    r = heading_size_report([(types, _rows(gt))], [(types, _rows(det, np.ones(5)))])
    v = r["flipped_by_view"]
    assert v["end_on"] == {"cars": 2, "flipped": 0.5}
    assert v["oblique"] == {"cars": 1, "flipped": 0.0}
    assert v["side_on"] == {"cars": 2, "flipped": 0.5}


def test_constant_size_predictions_have_ratio_zero_and_low_scores_are_not_matched():
    rng = np.random.default_rng(1)
    gt = _cars(rng, 20)
    det = gt.copy()
    det[:, 3:6] = [1.56, 1.6, 3.9]  # the anchor for every car
    scores = np.full(20, 0.9)
    scores[:5] = 0.1
    r = heading_size_report([(["Car"] * 20, _rows(gt))], [(["Car"] * 20, _rows(det, scores))])
    assert r["matched"] <= 15
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in r["size_std_ratio"].values())


def test_match_is_one_to_one_by_score():
    gt = np.array([[0, 0, 0, 4, 1.6, 1.5, 0.0]])
    det = np.array([[0, 0, 0, 4, 1.6, 1.5, 0.0], [0.1, 0, 0, 4, 1.6, 1.5, 0.0]])
    gi, di = match(gt, det, np.array([0.2, 0.9]))
    assert gi.tolist() == [0] and di.tolist() == [1]


def test_report_folders_reads_kitti_files_and_gives_ap(tmp_path):
    """Perfect detections: no heading error, the labels' spread, 3D AP 100 (48 cars: the
    R40 metric needs >= 40 GT boxes to reach 100 at all)."""
    from parta2.data.kitti import KittiObject, write_label

    rng = np.random.default_rng(2)
    (tmp_path / "gt").mkdir()
    (tmp_path / "det").mkdir()
    for f in range(8):
        gt = _cars(rng, 6)
        box2d = [[100 + 150 * i, 120, 200 + 150 * i, 260] for i in range(6)]
        write_label(tmp_path / "gt" / f"{f:06d}.txt", [
            KittiObject("Car", 0.0, 0, -1.0, bb, b[3:6], b[:3], b[6]) for bb, b in zip(box2d, gt)])
        write_label(tmp_path / "det" / f"{f:06d}.txt", [
            KittiObject("Car", 0.0, 0, -1.0, bb, b[3:6], b[:3], b[6], score=0.95 - 0.01 * i - 0.05 * f)
            for i, (bb, b) in enumerate(zip(box2d, gt))])
    r = report_folders(tmp_path / "gt", tmp_path / "det")
    assert r["frames"] == 8 and r["matched"] == 48
    assert r["median_heading_error"] == pytest.approx(0.0, abs=1e-3)
    assert all(v == pytest.approx(1.0, abs=1e-3) for v in r["size_std_ratio"].values())
    assert r["ap_3d_r40_moderate"] == pytest.approx(100.0, abs=0.5)
