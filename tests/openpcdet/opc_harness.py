"""Run a parta2 model converted from OpenPCDet weights and record every stage under the names
of the OpenPCDet reference fixtures (``../shared/reference/openpcdet-parta2*/README.md``).

Not a test module: ``conftest.py`` puts this folder on ``sys.path``. ``PARTA2_TEST_DEVICE``
(default ``cpu``; ``cuda`` in ``benchmarks/gpu_check.sh``) picks the device the model runs on;
the recorded stages come back on the CPU.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from pathlib import Path

import numpy as np
import torch

from parta2.engine.config import load_config
from parta2.model.builder import build_model
from parta2.model.openpcdet import from_openpcdet
from parta2.model.roi_coder import decode_refinement
from parta2.model.roi_head import pool_rois, postprocess
from parta2.ops.voxelize import voxel_centers
from parta2.structures import Batch

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
SHARED = ROOT.parent / "shared" / "reference"
CONFIGS = {"anchor": ROOT / "configs" / "openpcdet_parta2_kitti.yaml",
           "free": ROOT / "configs" / "openpcdet_parta2_free_kitti.yaml"}
DEVICE = torch.device(os.environ.get("PARTA2_TEST_DEVICE", "cpu"))
MANIFESTS = {"anchor": HERE / "fixtures" / "openpcdet_parta2_manifest.json",
             "free": HERE / "fixtures" / "openpcdet_parta2_free_manifest.json"}


def regenerate_weights(manifest: dict) -> dict[str, torch.Tensor]:
    """The fixture's deterministic OpenPCDet state dict (README "The weights"), in OpenPCDet's
    key names and layouts."""
    sd = {}
    c = torch.tensor(0.1, dtype=torch.float32)
    for e in manifest["entries"]:
        key, shape, rule = e["key"], e["shape"], e["rule"]
        g = torch.Generator()
        g.manual_seed(zlib.crc32(key.encode()))
        if rule == "unchanged":
            sd[key] = torch.zeros(shape, dtype=getattr(torch, e["dtype"]))
        elif rule == "bn_weight":
            sd[key] = torch.randn(shape, generator=g, dtype=torch.float32) * c + 1.0
        elif rule in ("bn_bias", "bn_running_mean", "bias"):
            sd[key] = torch.randn(shape, generator=g, dtype=torch.float32) * c
        elif rule == "bn_running_var":
            sd[key] = torch.rand(shape, generator=g, dtype=torch.float32) + 0.5
        elif rule == "weight_fanin":
            scale = torch.tensor(np.float32(1.0 / math.sqrt(e["fan_in"])))
            sd[key] = torch.randn(shape, generator=g, dtype=torch.float32) * scale
        else:
            raise ValueError(f"unknown weight rule {rule!r} for {key}")
    return sd


def load_manifest(variant: str) -> dict:
    return json.loads(MANIFESTS[variant].read_text())


def converted_model(variant: str):
    """(model in eval mode with the fixture's weights, config)."""
    cfg = load_config(CONFIGS[variant])
    model = build_model(cfg.model, cfg.data.classes)
    sd = from_openpcdet(regenerate_weights(load_manifest(variant)), model.state_dict())
    model.load_state_dict(sd, strict=True)
    return model.to(DEVICE).eval(), cfg


def batch_from_voxels(voxel_features: torch.Tensor, voxel_coords_zyx: torch.Tensor,
                      num_points: torch.Tensor, cfg) -> Batch:
    """A one-frame Batch in the fixture's voxel order."""
    coords = torch.cat([torch.zeros_like(voxel_coords_zyx[:, :1]), voxel_coords_zyx], 1).long()
    d = cfg.data
    return Batch(
        batch_size=1, voxel_features=voxel_features.float(), voxel_coords=coords,
        voxel_num_points=num_points.long(),
        voxel_centers=voxel_centers(coords, d.voxel_size, d.point_cloud_range),
        gt_boxes=torch.zeros(1, 1, 7), gt_labels=torch.zeros(1, 1, dtype=torch.int64),
        spatial_shape=d.spatial_shape, voxel_size=tuple(d.voxel_size),
        point_cloud_range=tuple(d.point_cloud_range), frame_ids=["000000"],
    ).to(DEVICE)


def _sparse(rec: dict, name: str, x) -> None:
    rec[f"{name}.features"] = x.features.detach()
    rec[f"{name}.indices"] = x.indices.detach().int()
    rec[f"{name}.spatial_shape"] = [int(s) for s in x.spatial_shape]


@torch.no_grad()
def run_stages(model, cfg, batch: Batch, rois: torch.Tensor | None = None,
               roi_labels: torch.Tensor | None = None) -> dict:
    """Every stage of one eval forward, named and laid out as the fixture's keys.

    ``rois`` (1, R, 7) / ``roi_labels`` (1, R) replace the proposals (the ``_gtrois`` run).
    """
    rec: dict = {}
    hooks = []

    def on(module, fn):
        hooks.append(module.register_forward_hook(lambda m, i, o: fn(o)))

    bb = model.backbone
    for name in ("conv_input", "conv1", "conv2", "conv3", "conv4"):
        on(getattr(bb, name), lambda o, n=name: _sparse(rec, f"backbone_3d.{n}", o))
    for k, name in ((4, "inv_conv4"), (3, "inv_conv3"), (2, "inv_conv2"), (1, "conv5")):
        on(getattr(bb, f"up{k}").up, lambda o, n=name: _sparse(rec, f"backbone_3d.{n}", o))
    if hasattr(model, "bev"):
        on(model.bev.conv_out, lambda o: _sparse(rec, "backbone_3d.conv_out", o))
        on(model.bev, lambda o: rec.__setitem__("map_to_bev.spatial_features", o))
        on(model.rpn, lambda o: rec.__setitem__("backbone_2d.spatial_features_2d", o.contiguous()))
    agg = model.roi_head.aggregation
    on(agg.part, lambda o: _sparse(rec, "roi_head.conv_part", o))
    on(agg.sem, lambda o: _sparse(rec, "roi_head.conv_rpn", o))
    on(model.roi_head.shared_fc, lambda o: rec.__setitem__("roi_head.shared_feature", o.unsqueeze(-1)))
    on(model.roi_head.score_out, lambda o: rec.__setitem__("roi_head.rcnn_cls", o))
    on(model.roi_head.box_out, lambda o: rec.__setitem__("roi_head.rcnn_reg", o))
    if hasattr(model, "anchor_head"):
        on(model.anchor_head, lambda o: rec.__setitem__("anchor_preds", o))
    else:
        on(model.free_head, lambda o: rec.__setitem__("point_head.point_box_preds", o))
    if rois is not None:
        rois, roi_labels = rois.to(batch.device), roi_labels.to(batch.device)
    try:
        out = _run(model, cfg, batch, rois, roi_labels, rec)
    finally:
        for h in hooks:
            h.remove()
    return {k: _cpu(v) for k, v in out.items()}


def _cpu(v):
    if isinstance(v, torch.Tensor):
        return v.cpu()
    if isinstance(v, tuple):
        return tuple(_cpu(x) for x in v)
    return v


def _run(model, cfg, batch, rois, roi_labels, rec) -> dict:
    s1 = model.forward_stage_one(batch, need_proposals=True)
    pts = s1.points
    rec["vfe.voxel_features"] = batch.voxel_features
    rec["backbone_3d.point_features"] = pts.features
    rec["backbone_3d.point_coords"] = torch.cat([torch.zeros_like(pts.coords[:, :1]), pts.coords], 1)
    rec["point_head.point_cls_preds"] = pts.seg_logits
    rec["point_head.point_part_preds"] = pts.part_logits
    rec["point_head.point_cls_scores"] = pts.seg_scores
    rec["point_head.point_part_offset"] = pts.part_locs
    rec["candidates"] = (s1.boxes, s1.scores, s1.labels)
    if "anchor_preds" in rec:
        preds = rec.pop("anchor_preds")
        h, w = rec["backbone_2d.spatial_features_2d"].shape[2:]
        rec["dense_head.cls_preds"] = preds.cls_logits.reshape(1, h, w, -1)
        rec["dense_head.box_preds"] = preds.box_deltas.reshape(1, h, w, -1)
        rec["dense_head.dir_cls_preds"] = preds.dir_logits.reshape(1, h, w, -1)
        rec["dense_head.cls_logits_flat"] = preds.cls_logits[0]
    rec["point_head.batch_box_preds"] = s1.boxes
    prop = s1.proposals
    if rois is None:
        valid = prop.valid[0]
        r_boxes, r_labels = prop.rois[0][valid], prop.roi_labels[0][valid]
        rec["roi_head.rois"] = prop.rois
        rec["roi_head.roi_labels"] = prop.roi_labels
    else:
        r_boxes, r_labels = rois[0], roi_labels[0]
        rec["roi_head.rois"] = rois
        rec["roi_head.roi_labels"] = roi_labels
    head = model.roi_head
    r_batch = torch.zeros(r_boxes.shape[0], dtype=torch.int64, device=r_boxes.device)
    pooled = pool_rois(pts, head.pool_boxes(r_boxes, r_labels), r_batch, 1, head.cfg, head.pooled_part)
    rec["roi_head.pooled_part_features"] = pooled.part
    rec["roi_head.pooled_rpn_features"] = pooled.features
    rec["roi_head.occupied"] = pooled.occupied
    preds = head.predict(pts, r_boxes, r_labels, r_batch, 1)
    boxes = decode_refinement(preds.box_deltas, r_boxes, head.cfg.wrap_heading)
    scores = torch.sigmoid(preds.score_logits)
    rec["roi_head.batch_cls_preds"] = preds.score_logits.view(1, -1, 1)
    rec["roi_head.batch_box_preds"] = boxes.unsqueeze(0)
    det = postprocess(boxes, scores, r_labels, r_batch, 1, head.cfg, list(cfg.data.classes))[0]
    rec["final.pred_boxes"], rec["final.pred_scores"], rec["final.pred_labels"] = (
        det.boxes, det.scores, det.labels)
    return rec
