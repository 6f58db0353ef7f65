"""The camera-free metric (``parta2.eval.lidar``): agreement with the KITTI metric when both
have their difficulty filter off, and what range bands and points-in-box levels do."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from parta2.cli import main
from parta2.data.custom import LidarLabels, write_lidar_label
from parta2.eval.kitti import evaluate
from parta2.eval.lidar import evaluate_lidar, points_difficulty, range_difficulty

CLASSES = ["Car", "Pedestrian", "Cyclist"]
KITTI_NEIGHBOURS = {"Car": ["Van"], "Pedestrian": ["Person_sitting"]}


def _labels(boxes, names, scores=None, num_points=None) -> LidarLabels:
    return LidarLabels(np.asarray(boxes, np.float64).reshape(-1, 7), np.array(names, "<U16"),
                       None if scores is None else np.asarray(scores, np.float64),
                       num_points=None if num_points is None else np.asarray(num_points))


def car(x, y, yaw=0.0):
    return [x, y, -0.9, 3.9, 1.6, 1.56, yaw]


@pytest.fixture(scope="module")
def synthetic_kitti(tmp_path_factory):
    """GT and noisy detections of a synthetic KITTI set, in both forms: KITTI objects
    (camera frame, through each frame's calibration) and LiDAR-frame labels."""
    from parta2.data.kitti import read_calib, read_label
    from parta2.data.kitti.frame import detections_to_kitti, objects_to_lidar_boxes
    from parta2.data.synthetic import generate_dataset
    from parta2.structures import Detections

    root = tmp_path_factory.mktemp("synth_kitti")
    generate_dataset(root, frames=8, seed=1, progress=False)
    rng = np.random.default_rng(0)
    gt_k, det_k, gt_l, det_l = [], [], [], []
    for i in range(8):
        objs = read_label(root / "training" / "label_2" / f"{i:06d}.txt")
        calib = read_calib(root / "training" / "calib" / f"{i:06d}.txt")
        real = [o for o in objs if o.type != "DontCare"]
        boxes, names = objects_to_lidar_boxes(real, calib), np.array([o.type for o in real])
        gt_k.append(objs)
        gt_l.append(_labels(boxes, names))
        keep = np.isin(names, CLASSES) & (rng.random(len(names)) < 0.85)  # some missed
        det = boxes[keep].copy()
        det[:, :2] += rng.normal(0, 0.04, (len(det), 1)) * det[:, 3:5]  # scaled to the box
        det[:, 3:6] *= rng.uniform(0.9, 1.1, (len(det), 3))
        det[:, 6] += rng.normal(0, 0.05, len(det))
        fp = np.column_stack([rng.uniform(5, 40, 3), rng.uniform(-15, 15, 3), np.full(3, -0.9),
                              np.full(3, 3.9), np.full(3, 1.6), np.full(3, 1.5),
                              rng.uniform(-3, 3, 3)])
        det = np.concatenate([det, fp])
        det_names = [*names[keep], "Car", "Car", "Car"]
        d = Detections(boxes=torch.from_numpy(det).float(),
                       scores=torch.from_numpy(rng.random(len(det))).float(),
                       labels=torch.tensor([CLASSES.index(n) + 1 for n in det_names]),
                       names=CLASSES, frame_id=f"{i:06d}")
        det_k.append(detections_to_kitti(d, calib, (375, 1242)))
        det_l.append(_labels(d.boxes.double().numpy(), det_names, d.scores.double().numpy()))
    return gt_k, det_k, gt_l, det_l


def test_agrees_with_the_kitti_metric_when_both_difficulty_filters_are_off(synthetic_kitti):
    gt_k, det_k, gt_l, det_l = synthetic_kitti
    kitti = evaluate(gt_k, det_k, CLASSES, overlap_sets=("strict",), difficulty_filter=False)
    lidar = evaluate_lidar(gt_l, det_l, CLASSES, "none", neighbours=KITTI_NEIGHBOURS)
    assert lidar["difficulty"]["name"] == "none"
    for c in CLASSES:
        assert lidar[c]["min_overlap"]["3d"] == kitti[c]["min_overlap"]["3d"]
        for ap in ("AP_R11", "AP_R40"):
            for m in ("bev", "3d"):
                assert kitti[c][ap][m][0] == kitti[c][ap][m][2]  # the filter is off
                assert lidar[c][ap][m][0] == pytest.approx(kitti[c][ap][m][0], abs=1e-9), (c, ap, m)
    assert 20 < lidar["Car"]["AP_R40"]["3d"][0] < 95  # a case that exercises the matching
    # and with KITTI's filter on, its levels differ from each other: the camera was used
    on = evaluate(gt_k, det_k, ["Car"], overlap_sets=("strict",))
    assert on["Car"]["AP_R40"]["3d"] != kitti["Car"]["AP_R40"]["3d"]


N = 41  # frames of the hand-built cases: the 41-point sampling needs many GT boxes (as D41)


def _frames(gt_boxes, gt_num_points, det_boxes, det_scores):
    """N copies of one frame (detection scores lowered a little per copy)."""
    gt = [_labels(gt_boxes, ["Car"] * len(gt_boxes), num_points=gt_num_points) for _ in range(N)]
    det = [_labels(det_boxes, ["Car"] * len(det_boxes), np.asarray(det_scores) - 0.001 * i)
           for i in range(N)]
    return gt, det


def test_range_bands_ignore_other_bands_and_name_the_definition():
    # a found car at 10 m, a missed one at 40 m, a false positive at 60 m scoring highest
    gt, det = _frames([car(10, 0), car(40, 0)], None, [car(10.05, 0), car(60, 5)], [0.9, 0.95])
    res = evaluate_lidar(gt, det, ["Car"], range_difficulty())
    assert res["difficulty"]["levels"] == ["0-30m", "30-50m", "50m+"]
    assert "[0, 30)" in res["difficulty"]["definition"]
    assert res["Car"]["num_gt"] == [N, N, 0]
    r40 = res["Car"]["AP_R40"]["3d"]
    assert r40[0] == pytest.approx(100.0)  # the 60 m false positive is outside the band
    assert r40[1] == 0.0 and r40[2] == 0.0
    # without bands it outranks every true one: precision <= 1/2, recall <= 1/2
    whole = evaluate_lidar(gt, det, ["Car"], "none")["Car"]["AP_R40"]["3d"][0]
    assert 0 < whole < 26


def test_a_detection_across_a_band_edge_counts_in_neither_band():
    gt, det = _frames([car(29.9, 0)], None, [car(30.1, 0)], [0.9])
    res = evaluate_lidar(gt, det, ["Car"], range_difficulty((0, 30, 50)))
    assert res["Car"]["num_gt"] == [N, 0]
    # band 0: the GT's only match is a detection of band 1 (ignored there): not a TP;
    # band 1: that detection matches a GT ignored there: not a false positive
    assert res["Car"]["AP_R40"]["bev"] == [0.0, 0.0]
    assert evaluate_lidar(gt, det, ["Car"], "none")["Car"]["AP_R40"]["bev"] == [pytest.approx(100)]


def test_points_levels_differ_where_kitti_faked_2d_boxes_would_not():
    gt, det = _frames([car(10, 0), car(20, 5), car(30, -5)], [200, 30, 6],
                      [car(10, 0), car(20, 5)], [0.9, 0.8])  # the 6-point car is missed
    res = evaluate_lidar(gt, det, ["Car"], points_difficulty((50, 20, 5)))
    assert res["Car"]["num_gt"] == [N, 2 * N, 3 * N]
    easy, moderate, hard = res["Car"]["AP_R40"]["3d"]
    assert easy == pytest.approx(100.0) and moderate == pytest.approx(100.0)
    assert hard == pytest.approx(100 * 27 / 40)  # recall reaches 2/3: 27 of the 40 points
    with pytest.raises(ValueError, match="num_points"):
        evaluate_lidar([_labels([car(10, 0)], ["Car"])], det[:1], ["Car"], "points")


def test_eval_command_on_camera_free_folders_writes_the_definitions(tmp_path, capsys):
    gt_dir, det_dir, pts_dir = tmp_path / "labels", tmp_path / "results", tmp_path / "points"
    pts_dir.mkdir()
    rng = np.random.default_rng(0)
    for i in range(N):
        boxes = np.array([car(10 + i / N, 0), car(40, 3)])
        write_lidar_label(gt_dir / f"{i:06d}.txt", boxes, ["Car", "Car"])
        write_lidar_label(det_dir / f"{i:06d}.txt", boxes[:1], ["Car"], [0.9 - 0.001 * i])
        inside = boxes[0, :3] + rng.uniform(-0.5, 0.5, (60, 3)) * [3.9, 1.6, 1.5]
        np.save(pts_dir / f"{i:06d}.npy", np.c_[inside, np.zeros(60)].astype(np.float32))
    out = tmp_path / "m.json"
    rc = main(["eval", "--gt", str(gt_dir), "--det", str(det_dir), "--classes", "Car",
               "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "camera-free metric" in text and "0-30m" in text
    data = json.loads(out.read_text())
    assert data["metric"] == "lidar" and set(data["lidar"]) == {"range", "points"}
    assert data["lidar"]["points"]["difficulty"]["definition"].startswith("points in the GT box")
    assert data["lidar"]["range"]["Car"]["AP_R40"]["3d"][:2] == [pytest.approx(100.0), 0.0]
    # the far car has no point: ignored at every points level
    assert data["lidar"]["points"]["Car"]["num_gt"] == [N, N, N]
    rc = main(["eval", "--gt", str(gt_dir), "--det", str(det_dir), "--difficulty", "points",
               "--points", str(tmp_path / "nowhere")])
    assert rc == 1 and "nowhere" in capsys.readouterr().err
