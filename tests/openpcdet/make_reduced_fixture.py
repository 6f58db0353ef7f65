"""Write ``fixtures/openpcdet_reduced.pt``: the part of the OpenPCDet reference fixtures
(``../shared/reference/openpcdet-parta2*/``, ~120 MB) that the project keeps (~5 MB).

What is kept, per fixture (anchor natural, anchor ``_gtrois``, free):
- the inputs in full (points, mean voxel features, voxel coordinates, counts);
- per sparse stage: the row count, a SHA-256 of its sorted active sites, and 1,000 rows
  drawn at random (indices + features);
- per-point outputs (point head, free boxes): the same 1,000 sampled voxels;
- the BEV maps' per-channel sums, absolute sums and 5,000 sampled entries; 5,000 sampled
  positions of the dense-head maps and the top-4,096 decoded anchors;
- RoI pooling: the occupied cells only (indices + both volumes);
- everything after the pooling in full (RoIs, RCNN features and outputs, final boxes).

Run from the project root: ``python tests/openpcdet/make_reduced_fixture.py``.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
SHARED = HERE.parents[1].parent / "shared" / "reference"
OUT = HERE / "fixtures" / "openpcdet_reduced.pt"
ROWS = 1000
SAMPLES = 5000

SPARSE_STAGES = ["conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out", "inv_conv4",
                 "inv_conv3", "inv_conv2"]
SAME_SITES = {"conv1": "conv_input", "inv_conv2": "conv_input", "inv_conv3": "conv2",
              "inv_conv4": "conv3"}
POINT_KEYS = ["backbone_3d.point_features", "point_head.point_cls_preds",
              "point_head.point_part_preds", "point_head.point_cls_scores",
              "point_head.point_part_offset", "point_head.point_box_preds",
              "point_head.batch_box_preds"]
FULL_KEYS = ["roi_head.rois", "roi_head.roi_scores", "roi_head.roi_labels",
             "roi_head.shared_feature", "roi_head.rcnn_cls", "roi_head.rcnn_reg",
             "roi_head.batch_cls_preds", "roi_head.batch_box_preds",
             "final.pred_boxes", "final.pred_scores", "final.pred_labels",
             "dense_head.batch_cls_preds.top4096_index", "dense_head.batch_cls_preds.top4096",
             "dense_head.batch_box_preds.top4096_index", "dense_head.batch_box_preds.top4096"]


def site_digest(indices: torch.Tensor) -> str:
    """SHA-256 of the sorted int64 linear keys of (V, 4) ``[b, a, b, c]`` sites."""
    idx = indices.long()
    key = ((idx[:, 0] * 4096 + idx[:, 1]) * 4096 + idx[:, 2]) * 4096 + idx[:, 3]
    return hashlib.sha256(torch.sort(key).values.numpy().tobytes()).hexdigest()


def reduce(ref: dict, gen: torch.Generator, inputs: bool) -> dict:
    out: dict = {}
    if inputs:
        for k in ("input.points", "vfe.voxel_features", "input.voxel_coords",
                  "input.voxel_num_points"):
            out[k] = ref[k].clone()
        out["input.voxel_coords"] = out["input.voxel_coords"].short()
    v = ref["input.voxel_coords"].shape[0] if "input.voxel_coords" in ref else None
    for name in SPARSE_STAGES:
        k = f"backbone_3d.{name}"
        if f"{k}.features" not in ref:
            continue
        feats = ref[f"{k}.features"]
        idx = ref.get(f"{k}.indices")
        if idx is None:  # dropped duplicates (free README): the paired level's sites
            idx = ref[f"backbone_3d.{SAME_SITES[name]}.indices"]
        rows = torch.randperm(feats.shape[0], generator=gen)[:ROWS]
        out[f"{k}.count"] = int(feats.shape[0])
        out[f"{k}.sites_sha256"] = site_digest(idx)
        out[f"{k}.sample_indices"] = idx[rows].short()
        out[f"{k}.sample_features"] = feats[rows].clone()
    if v is not None:
        rows = torch.randperm(v, generator=gen)[:ROWS]
        out["point_rows"] = rows
        for k in POINT_KEYS:
            if k in ref:
                out[k + ".sample"] = ref[k][rows].clone()
    for k in ("map_to_bev.spatial_features", "backbone_2d.spatial_features_2d"):
        if f"{k}.shape" in ref:
            out[f"{k}.shape"] = ref[f"{k}.shape"]
            out[f"{k}.channel_sum"] = ref[f"{k}.channel_sum"]
            out[f"{k}.abs_sum"] = ref[f"{k}.abs_sum"]
            out[f"{k}.sample_flat_index"] = ref[f"{k}.sample_flat_index"][:SAMPLES].clone()
            out[f"{k}.sample_value"] = ref[f"{k}.sample_value"][:SAMPLES].clone()
    for k in ("dense_head.cls_preds", "dense_head.box_preds", "dense_head.dir_cls_preds"):
        if k in ref:
            flat = ref[k].reshape(-1)
            pick = torch.randperm(flat.numel(), generator=gen)[:SAMPLES]
            out[f"{k}.shape"] = torch.tensor(ref[k].shape)
            out[f"{k}.sample_flat_index"] = pick
            out[f"{k}.sample_value"] = flat[pick].clone()
    if "roi_head.pooled_part_features" in ref:
        part, rpn = ref["roi_head.pooled_part_features"], ref["roi_head.pooled_rpn_features"]
        occ = part.sum(dim=-1).nonzero()  # OpenPCDet's sparse_idx rule
        at = tuple(occ.unbind(1))
        out["roi_head.pooled.occupied_cells"] = occ.short()
        out["roi_head.pooled_part_features.cells"] = part[at].clone()
        out["roi_head.pooled_rpn_features.cells"] = rpn[at].clone()
        out["roi_head.pooled.abs_sum"] = torch.tensor(
            [float(part.double().abs().sum()), float(rpn.double().abs().sum())], dtype=torch.float64)
    for k in ("roi_head.conv_part.features", "roi_head.conv_rpn.features"):
        if k in ref:
            feats = ref[k]
            rows = torch.randperm(feats.shape[0], generator=gen)[: 2 * ROWS]
            out[k.replace(".features", ".count")] = int(feats.shape[0])
            out[k.replace(".features", ".sample_rows")] = rows
            out[k.replace(".features", ".sample_features")] = feats[rows].clone()
    for k in FULL_KEYS:
        if k in ref:
            out[k] = ref[k]
    # own storage for every tensor (a slice of a loaded tensor would save its whole storage)
    return {k: v.clone().contiguous() if isinstance(v, torch.Tensor) else v for k, v in out.items()}


def main() -> int:
    if not SHARED.is_dir():
        print(f"{SHARED} not found", file=sys.stderr)
        return 1
    gen = torch.Generator().manual_seed(2024)
    load = lambda p: torch.load(SHARED / p, weights_only=True)  # noqa: E731
    data = {
        "anchor": reduce(load("openpcdet-parta2/synth_000000.pt"), gen, inputs=True),
        "anchor_gtrois": reduce(load("openpcdet-parta2/synth_000000_gtrois.pt"), gen, inputs=False),
        "free": reduce(load("openpcdet-parta2-free/synth_000000.pt"), gen, inputs=False),
    }
    g = load("openpcdet-parta2/synth_000000_gtrois.pt")
    data["anchor_gtrois"]["input.rois"] = g["input.rois"].clone()
    data["anchor_gtrois"]["input.roi_labels"] = g["input.roi_labels"].clone()
    torch.save(data, OUT)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
