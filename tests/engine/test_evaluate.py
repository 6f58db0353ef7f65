"""Evaluation engine: LiDAR -> KITTI result files, metrics.json, recall and part error.

An "oracle" model returns the ground truth (converted to LiDAR by the dataset)
as detections and proposals, and the exact part locations. Its result files
must hold the GT labels' 3D boxes again (the conversions are exact), so its
BEV/3D APs equal those of the GT labels scored as detections with the same
scores — not 100: with two frames there are fewer than 41 GT objects and the
KITTI curve is indexed by score threshold, which caps AP — recall must be
100 and the part error 0, and ``parta2 eval`` on the written folder must give
the same table.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from parta2.data.dataset import KittiDataset
from parta2.data.kitti import Calibration, read_label
from parta2.data.kitti.frame import detections_to_kitti
from parta2.engine.config import load_config
from parta2.engine.evaluate import evaluate_model
from parta2.eval.kitti import evaluate, evaluate_folders
from parta2.geometry import boxes_camera_to_lidar, points_in_boxes
from parta2.geometry.coders import part_location_targets
from parta2.structures import Detections


class Oracle(nn.Module):
    def __init__(self, names):
        super().__init__()
        self.names = names
        self.dummy = nn.Parameter(torch.zeros(1))

    def forward(self, batch):
        out = []
        for b in range(batch.batch_size):
            keep = batch.gt_labels[b] > 0
            boxes, labels = batch.gt_boxes[b][keep], batch.gt_labels[b][keep]
            scores = torch.linspace(0.9, 0.5, len(boxes))
            pts = batch.voxel_centers[batch.voxel_coords[:, 0] == b]
            owner = points_in_boxes(pts, boxes)
            part = torch.full_like(pts, 0.5)
            fg = owner >= 0
            part[fg] = part_location_targets(pts[fg], boxes[owner[fg]], clamp=True).float()
            out.append(Detections(boxes=boxes, scores=scores, labels=labels, names=self.names,
                                  frame_id=batch.frame_ids[b], point_coords=pts,
                                  point_part_locs=part, proposals=boxes.flip(0),
                                  proposal_scores=scores.flip(0)))
        return out


def test_detections_to_kitti_round_trip():

    calib = Calibration.typical()
    boxes = torch.tensor([[12.0, 3.0, -0.8, 4.0, 1.7, 1.5, 0.4], [30.0, -6.0, -1.0, 0.8, 0.6, 1.8, -2.9]])
    det = Detections(boxes=boxes, scores=torch.tensor([0.9, 0.3]), labels=torch.tensor([1, 2]),
                     names=["Car", "Pedestrian"])
    objs = detections_to_kitti(det, calib, (375, 1242))
    assert [o.type for o in objs] == ["Car", "Pedestrian"] and objs[1].score == pytest.approx(0.3)
    cam = torch.tensor(np.array([[*o.location, o.dimensions[2], o.dimensions[0], o.dimensions[1],
                                  o.rotation_y] for o in objs]))
    torch.testing.assert_close(boxes_camera_to_lidar(cam, calib).float(), boxes, atol=1e-5, rtol=0)
    for o, b in zip(objs, boxes):  # alpha = rotation_y - viewing angle, KITTI's (camera) way
        expect = o.rotation_y - math.atan2(o.location[0], o.location[2])
        # the same angle from the LiDAR frame: the camera's x is the LiDAR's -y (to within
        # the calibration's small rotation), so the ray term changes sign
        assert math.cos(o.alpha - (o.rotation_y + math.atan2(float(b[1]), float(b[0])))) > 0.999
        assert math.isclose(math.cos(o.alpha - expect), 1.0, abs_tol=1e-9)
        assert -math.pi <= o.alpha < math.pi
        x1, y1, x2, y2 = o.bbox
        assert 0 <= x1 < x2 <= 1241 and 0 <= y1 < y2 <= 374
    assert detections_to_kitti(Detections(boxes=torch.zeros(0, 7), scores=torch.zeros(0),
                                          labels=torch.zeros(0, dtype=torch.int64), names=[]),
                               calib, (375, 1242)) == []


def test_oracle_scores_perfectly(synth_root, tmp_path):
    cfg = load_config(None, ["data.sampler.enabled=false"])
    ds = KittiDataset(synth_root, "val", cfg.class_names, cfg.data, training=False)
    res = evaluate_model(Oracle(cfg.class_names), cfg, ds, out_dir=tmp_path, batch_size=2,
                         progress=False)
    assert res["num_frames"] == 2
    files = sorted(p.stem for p in (tmp_path / "data").iterdir())
    assert files == sorted(ds.frame_ids)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["flat"] == res["flat"] and (tmp_path / "kitti_table.txt").is_file()
    assert res["recall"]["Car"]["num_gt"] > 0
    for cls, rec in res["recall"].items():
        # every GT box is proposed; 100 RoIs hold them all (a frame of the varied synthetic
        # world can have more than 10 Cars, so the top 10 need not)
        assert rec["recall"]["0.7"]["100"] == pytest.approx(100.0), cls
    assert res["part_error"]["Car"]["mean"] == pytest.approx(0.0, abs=1e-6)
    # each detection is a GT label again; score the GT labels with the same scores
    gt_annos, as_dets = [], []
    for fid in ds.frame_ids:
        gt = read_label(synth_root / "training" / "label_2" / f"{fid}.txt")
        dets = read_label(tmp_path / "data" / f"{fid}.txt")
        targets = [o for o in gt if o.type in cfg.class_names]
        assert len(dets) == len(targets)
        matched = []
        for d in dets:
            g = min(targets, key=lambda o: np.abs(o.location - d.location).sum())
            np.testing.assert_allclose(d.location, g.location, atol=1e-5)
            np.testing.assert_allclose(d.dimensions, g.dimensions, atol=1e-6)
            assert math.cos(d.rotation_y - g.rotation_y) == pytest.approx(1.0)
            assert math.cos(d.alpha - g.alpha) == pytest.approx(1.0, abs=1e-6)  # KITTI's alpha
            matched.append(dataclasses.replace(g, score=d.score))
        gt_annos.append(gt)
        as_dets.append(matched)
    ideal = evaluate(gt_annos, as_dets, cfg.class_names)
    for cls in cfg.class_names:
        for ap in ("AP_R11", "AP_R40"):
            for m in ("bev", "3d", "aos"):
                assert res["kitti"][cls][ap][m] == pytest.approx(ideal[cls][ap][m]), (cls, ap, m)
    assert res["flat"]["Car/AP_R40/3d/moderate"] > 0
    # the files say the same through the folder evaluator (parta2 eval)
    folder = evaluate_folders(synth_root / "training" / "label_2", tmp_path / "data",
                              split_file=synth_root / "ImageSets" / "val.txt",
                              classes=cfg.class_names)
    assert folder == res["kitti"]


def test_result_2d_box_of_a_box_crossing_the_camera_plane():
    """A car beside the sensor, half behind the camera plane: its 2D box is the near-plane
    clipped projection (the synthetic labels' rule), not the whole image that projecting
    the corners behind the camera gives; a box wholly behind the camera gets 0 0 0 0."""
    from parta2.data.kitti.projection import project_lidar_boxes
    from parta2.data.synthetic import project_boxes
    from parta2.geometry import boxes_to_corners

    calib = Calibration.typical()
    size = (375, 1242)
    boxes = torch.tensor([[1.5, -2.0, -0.8, 4.0, 1.7, 1.5, 0.0],  # beside, to the right
                          [-10.0, 0.0, -0.8, 4.0, 1.7, 1.5, 0.0]])  # behind
    det = Detections(boxes=boxes, scores=torch.tensor([0.9, 0.8]), labels=torch.tensor([1, 1]),
                     names=["Car"])
    beside, behind = detections_to_kitti(det, calib, size)
    corners = calib.lidar_to_rect(boxes_to_corners(boxes[:1].double()).reshape(-1, 3)).reshape(1, 8, 3)
    naive = calib.boxes_to_image(corners, size)[0]
    assert float(naive[0]) == 0.0 and float(naive[2]) == 1241.0  # the whole width
    x1, y1, x2, y2 = beside.bbox
    assert x1 > size[1] / 2 and x2 == 1241.0 and y2 > y1  # the right edge of the image
    np.testing.assert_allclose(beside.bbox, project_lidar_boxes(boxes[:1], calib, size).clipped[0])
    np.testing.assert_allclose(beside.bbox, project_boxes(boxes[:1].numpy(), calib, size)[1][0])
    assert list(behind.bbox) == [0.0, 0.0, 0.0, 0.0]
