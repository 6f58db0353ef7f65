"""parta2 with converted OpenPCDet weights computes what OpenPCDet computes, stage by stage.

The oracle: OpenPCDet's own PartA2 / PartA2_free code run on CPU with deterministic weights
(``../shared/reference/openpcdet-parta2*/README.md``). The weights are regenerated here from
the manifests' rule in OpenPCDet's names and layouts, converted with
:func:`parta2.model.openpcdet.from_openpcdet`, and the fixture's voxels are fed to the
parta2 model. Every stage is compared: always against the committed reduced fixture
(``fixtures/openpcdet_reduced.pt``, ``make_reduced_fixture.py``), and against the whole
shared fixture when ``../shared`` is present.

Tolerance, every float stage: ``|ours - ref| <= 1e-4 |ref| + 2e-5 max|ref|`` element-wise
(float32 with a different summation order: the gather-GEMM-scatter sparse convs and the
56.6 M-weight FC sum the same terms in another order; measured max|diff| / max|ref| is
<= 1.2e-6 at every stage, docs/openpcdet.md). Sparse sites and RoI cells must be equal
exactly. Where the reference has score ties (the anchor fixture's natural RoIs and finals)
boxes are compared as sets.
"""

from __future__ import annotations

import pytest
import torch
from make_reduced_fixture import SAME_SITES, site_digest
from opc_harness import CONFIGS, HERE, SHARED, batch_from_voxels, converted_model, run_stages

from parta2.engine.config import load_config
from parta2.ops.voxelize import voxelize

REDUCED = torch.load(HERE / "fixtures" / "openpcdet_reduced.pt", weights_only=True)
RTOL, ATOL_REL = 1e-4, 2e-5
SPARSE = ["conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out", "inv_conv4", "inv_conv3",
          "inv_conv2"]


def close(ours: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    ours, ref = ours.detach().double(), ref.detach().double()
    assert ours.shape == ref.shape, f"{what}: shape {tuple(ours.shape)} vs {tuple(ref.shape)}"
    scale = float(ref.abs().max()) if ref.numel() else 0.0
    torch.testing.assert_close(ours, ref, rtol=RTOL, atol=ATOL_REL * max(scale, 1e-12),
                               msg=lambda m: f"{what}: {m}")


def as_set(boxes: torch.Tensor) -> torch.Tensor:
    """(K, 7) boxes sorted by (x, y, z) rounded to 1 mm, then exact x."""
    b = boxes.reshape(-1, 7).double()
    key = torch.round(b[:, 0] * 1000) * 1e12 + torch.round(b[:, 1] * 1000 + 1e5) * 1e3 + b[:, 2]
    return b[torch.argsort(key)]


def _inputs():
    r = REDUCED["anchor"]
    return r["vfe.voxel_features"], r["input.voxel_coords"].int(), r["input.voxel_num_points"]


@pytest.fixture(scope="module")
def anchor():
    torch.manual_seed(0)
    model, cfg = converted_model("anchor")
    batch = batch_from_voxels(*_inputs(), cfg)
    natural = run_stages(model, cfg, batch)
    g = REDUCED["anchor_gtrois"]
    gtrois = run_stages(model, cfg, batch, rois=g["input.rois"], roi_labels=g["input.roi_labels"])
    return natural, gtrois, cfg


@pytest.fixture(scope="module")
def free():
    model, cfg = converted_model("free")
    return run_stages(model, cfg, batch_from_voxels(*_inputs(), cfg)), cfg


# ------------------------------------------------------------------ shared checks

def check_sparse(rec: dict, ref: dict, name: str) -> None:
    k = f"backbone_3d.{name}"
    idx, feats = rec[f"{k}.indices"], rec[f"{k}.features"]
    assert idx.shape[0] == ref[f"{k}.count"], f"{name}: {idx.shape[0]} sites vs {ref[f'{k}.count']}"
    assert site_digest(idx) == ref[f"{k}.sites_sha256"], f"{name}: the active sites differ"
    lookup = {tuple(r): i for i, r in enumerate(idx.tolist())}
    rows = torch.tensor([lookup[tuple(r)] for r in ref[f"{k}.sample_indices"].int().tolist()])
    close(feats[rows], ref[f"{k}.sample_features"], f"{name} features")


def check_points(rec: dict, ref: dict, keys: list[str]) -> None:
    rows = ref["point_rows"]
    for k in keys:
        ours = rec[k].reshape(rec[k].shape[0], -1)[rows]
        close(ours, ref[k + ".sample"].reshape(ours.shape), k)


def check_pooled(rec: dict, ref: dict) -> None:
    occ = rec["roi_head.occupied"].nonzero()
    assert torch.equal(occ, ref["roi_head.pooled.occupied_cells"].long()), "occupied RoI cells differ"
    at = tuple(occ.unbind(1))
    close(rec["roi_head.pooled_part_features"][at], ref["roi_head.pooled_part_features.cells"],
          "avg-pooled part features")
    close(rec["roi_head.pooled_rpn_features"][at], ref["roi_head.pooled_rpn_features.cells"],
          "max-pooled point features")
    empty_part = rec["roi_head.pooled_part_features"].clone()
    empty_part[at] = 0
    assert float(empty_part.abs().sum()) == 0.0, "a cell without points holds a value"


def check_rcnn_branches(rec: dict, ref: dict) -> None:
    for name in ("conv_part", "conv_rpn"):
        k = f"roi_head.{name}"
        feats = rec[f"{k}.features"]
        assert feats.shape[0] == ref[f"{k}.count"], f"{name}: {feats.shape[0]} sites"
        close(feats[ref[f"{k}.sample_rows"]], ref[f"{k}.sample_features"], name)


# ------------------------------------------------------------------ anchor (PartA2.yaml)

def test_voxeliser_gives_the_fixture_voxels():
    """parta2's voxeliser on the fixture's points: the same voxels and mean features (as a set:
    OpenPCDet numbers voxels by first appearance, parta2 by grid position)."""
    r = REDUCED["anchor"]
    d = load_config(CONFIGS["anchor"]).data
    vox = voxelize(r["input.points"], d.voxel_size, d.point_cloud_range, d.max_points_per_voxel,
                   d.max_voxels_test)
    ref_c = r["input.voxel_coords"].long()
    assert vox.coords.shape == ref_c.shape
    ny, nx = 1600, 1408

    def order(c):
        return torch.argsort((c[:, 0] * ny + c[:, 1]) * nx + c[:, 2])

    o1, o2 = order(vox.coords), order(ref_c)
    assert torch.equal(vox.coords[o1], ref_c[o2])
    assert torch.equal(vox.num_points[o1], r["input.voxel_num_points"].long()[o2])
    close(vox.features[o1], r["vfe.voxel_features"][o2], "mean voxel features")


@pytest.mark.parametrize("name", SPARSE)
def test_anchor_unet_level(anchor, name):
    """Every UNetV2 level: the same active sites and features (parta2's UNet is UNetV2)."""
    check_sparse(anchor[0], REDUCED["anchor"], name)


def test_anchor_point_head(anchor):
    check_points(anchor[0], REDUCED["anchor"],
                 ["backbone_3d.point_features", "point_head.point_cls_preds",
                  "point_head.point_part_preds", "point_head.point_cls_scores",
                  "point_head.point_part_offset"])


def test_anchor_bev_and_rpn_maps(anchor):
    rec, ref = anchor[0], REDUCED["anchor"]
    for k in ("map_to_bev.spatial_features", "backbone_2d.spatial_features_2d"):
        t = rec[k]
        assert list(t.shape) == ref[f"{k}.shape"].tolist()
        close(t.reshape(-1)[ref[f"{k}.sample_flat_index"]], ref[f"{k}.sample_value"], k)
        close(t.double().sum(dim=(0, 2, 3)), ref[f"{k}.channel_sum"], f"{k} channel sums")
        assert abs(float(t.double().abs().sum() / ref[f"{k}.abs_sum"]) - 1) < 1e-6
    for k in ("dense_head.cls_preds", "dense_head.box_preds", "dense_head.dir_cls_preds"):
        t = rec[k]
        assert list(t.shape) == ref[f"{k}.shape"].tolist(), k
        close(t.reshape(-1)[ref[f"{k}.sample_flat_index"]], ref[f"{k}.sample_value"], k)


def test_anchor_decoded_top4096(anchor):
    """The 4,096 best anchors (OpenPCDet's flattened anchor order) and their decoded boxes:
    anchor generation (align_center False), box coder and direction classifier."""
    rec, ref = anchor[0], REDUCED["anchor"]
    logits = rec["dense_head.cls_logits_flat"]
    top = torch.topk(logits.max(dim=1).values, 4096).indices
    ref_idx = ref["dense_head.batch_cls_preds.top4096_index"]
    assert set(top.tolist()) == set(ref_idx.tolist())
    close(logits[ref_idx], ref["dense_head.batch_cls_preds.top4096"], "top-4096 logits")
    boxes = rec["candidates"][0]
    close(boxes[ref["dense_head.batch_box_preds.top4096_index"]], ref["dense_head.batch_box_preds.top4096"],
          "top-4096 decoded boxes")


def test_anchor_proposals_and_empty_roi_fallback(anchor):
    """The 100 natural RoIs (as a set: the reference scores tie) lie in empty space, so the
    RoI head convolves one dummy site per RoI (OpenPCDet ``fake_sparse_idx``): 100 equal rows."""
    rec, ref = anchor[0], REDUCED["anchor"]
    close(as_set(rec["roi_head.rois"]), as_set(ref["roi_head.rois"]), "RoIs")
    assert torch.equal(rec["roi_head.roi_labels"].sort().values, ref["roi_head.roi_labels"].sort().values)
    assert not bool(rec["roi_head.occupied"].any())
    for k in ("roi_head.shared_feature", "roi_head.rcnn_cls", "roi_head.rcnn_reg",
              "roi_head.batch_cls_preds"):
        close(rec[k], ref[k], k)  # every row equal, so the RoI order does not matter
    close(as_set(rec["roi_head.batch_box_preds"]), as_set(ref["roi_head.batch_box_preds"]),
          "refined boxes")
    close(as_set(rec["final.pred_boxes"]), as_set(ref["final.pred_boxes"]), "final boxes")
    close(rec["final.pred_scores"].sort().values, ref["final.pred_scores"].sort().values, "final scores")


def test_anchor_label_rois_through_the_rcnn(anchor):
    """The 13 label boxes as RoIs: RoI-aware pooling, the conv_part / conv_rpn branches, the
    FCs, decoding in the RoI frame and post-processing on real points."""
    rec, ref = anchor[1], REDUCED["anchor_gtrois"]
    check_pooled(rec, ref)
    check_rcnn_branches(rec, ref)
    for k in ("roi_head.shared_feature", "roi_head.rcnn_cls", "roi_head.rcnn_reg",
              "roi_head.batch_cls_preds", "roi_head.batch_box_preds", "final.pred_boxes",
              "final.pred_scores"):
        close(rec[k], ref[k], k)
    assert torch.equal(rec["final.pred_labels"], ref["final.pred_labels"])


# ------------------------------------------------------------------ free (PartA2_free.yaml)

@pytest.mark.parametrize("name", [n for n in SPARSE if n != "conv_out"])
def test_free_unet_level(free, name):
    check_sparse(free[0], REDUCED["free"], name)


def test_free_point_head_and_point_boxes(free):
    """Multi-class segmentation with MLPs, part offsets, the PointResidualCoder boxes."""
    check_points(free[0], REDUCED["free"],
                 ["point_head.point_cls_preds", "point_head.point_part_preds",
                  "point_head.point_cls_scores", "point_head.point_part_offset",
                  "point_head.point_box_preds", "point_head.batch_box_preds"])


def test_free_proposals_pooling_rcnn_and_finals(free):
    """Proposals from the points (top 9000, NMS 0.85, 100; distinct scores, so in order),
    pooling of [LiDAR xyz, score] (DISABLE_PART), the RCNN and the final boxes."""
    rec, ref = free[0], REDUCED["free"]
    close(rec["roi_head.rois"], ref["roi_head.rois"], "RoIs")
    assert torch.equal(rec["roi_head.roi_labels"], ref["roi_head.roi_labels"])
    check_pooled(rec, ref)
    check_rcnn_branches(rec, ref)
    for k in ("roi_head.shared_feature", "roi_head.rcnn_cls", "roi_head.rcnn_reg",
              "roi_head.batch_cls_preds", "roi_head.batch_box_preds"):
        close(rec[k], ref[k], k)
    close(as_set(rec["final.pred_boxes"]), as_set(ref["final.pred_boxes"]), "final boxes")
    close(rec["final.pred_scores"], ref["final.pred_scores"], "final scores")
    assert torch.equal(rec["final.pred_labels"], ref["final.pred_labels"])


# ------------------------------------------------------------------ the whole shared fixtures

def _shared(path: str) -> dict:
    f = SHARED / path
    if not f.is_file():
        pytest.skip(f"{f} not found: the whole OpenPCDet reference fixtures live in ../shared "
                    "(the reduced fixture still checks every stage)")
    return torch.load(f, weights_only=True)


def _check_full(rec: dict, ref: dict, sets: set[str]) -> int:
    """Every float tensor of ``ref`` that ``rec`` has; sparse features matched by site."""
    checked = 0
    for k, v in ref.items():
        if not isinstance(v, torch.Tensor) or k not in rec or not isinstance(rec[k], torch.Tensor):
            continue
        ours = rec[k]
        if k.endswith(".indices"):  # the same site set; parta2 orders the rows differently
            assert site_digest(ours) == site_digest(v), k
            checked += 1
            continue
        level = k.split(".")[1] if k.startswith("backbone_3d.") else ""
        if k.endswith(".features") and f"backbone_3d.{level}.indices" in rec:
            idx_key = f"backbone_3d.{level}.indices"
            if idx_key not in ref:  # a dropped duplicate: the paired level's sites
                idx_key = f"backbone_3d.{SAME_SITES.get(level, 'conv_input')}.indices"
            ref_idx = ref[idx_key]
            lookup = {tuple(r): i for i, r in enumerate(rec[f"backbone_3d.{level}.indices"].tolist())}
            rows = torch.tensor([lookup[tuple(r)] for r in ref_idx.int().tolist()])
            close(ours[rows], v, k)
        elif k in sets and v.is_floating_point() and v.shape[-1] == 7:
            close(as_set(ours), as_set(v), k)
        elif k in sets:
            assert torch.equal(ours.reshape(-1).sort().values.double(), v.reshape(-1).sort().values.double()), k
        elif v.is_floating_point():
            close(ours, v, k)
        else:
            assert torch.equal(ours.long(), v.long()), k
        checked += 1
    return checked


def test_whole_shared_anchor_fixture(anchor):
    ref = _shared("openpcdet-parta2/synth_000000.pt")
    sets = {"roi_head.rois", "roi_head.batch_box_preds", "final.pred_boxes", "roi_head.roi_labels",
            "final.pred_labels", "roi_head.roi_scores", "final.pred_scores"}
    rec = dict(anchor[0])
    rec.pop("roi_head.pooled_part_features")  # all-empty: compared below
    assert _check_full(rec, ref, sets) >= 30
    assert float(ref["roi_head.pooled_part_features"].abs().sum()) == 0.0
    assert float(anchor[0]["roi_head.pooled_part_features"].abs().sum()) == 0.0
    g = _shared("openpcdet-parta2/synth_000000_gtrois.pt")
    assert _check_full(anchor[1], g, set()) >= 14


def test_whole_shared_free_fixture(free):
    ref = _shared("openpcdet-parta2-free/synth_000000.pt")
    assert _check_full(free[0], ref, {"final.pred_boxes"}) >= 30
