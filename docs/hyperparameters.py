"""The paper's hyper-parameters against the configs: the table in docs/decisions.md.

    python docs/hyperparameters.py           # print the table
    python docs/hyperparameters.py --write   # rewrite it in docs/decisions.md

Every row names a hyper-parameter, where the paper gives it (the section or equation
label in ``paper/part-a2-paper.tex``), the paper's value, and the value each config
holds — read from the YAML files through ``load_config``, so the table cannot drift
from them (``tests/test_hyperparameters.py`` fails when docs/decisions.md is stale).
A KITTI config whose value differs from the paper's must say why (``why``); a row the
paper is silent on says where the value comes from. The demo config's departures are
listed in the same rows (``demo``), marked demo-only.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "anchor": ROOT / "configs" / "parta2_anchor_kitti.yaml",
    "free": ROOT / "configs" / "parta2_free_kitti.yaml",
    "demo": ROOT / "configs" / "parta2_car_synth_demo.yaml",
}
DOC = ROOT / "docs" / "decisions.md"
BEGIN, END = "<!-- hyperparameters:begin -->", "<!-- hyperparameters:end -->"
SILENT = None  # the paper gives no value


@dataclass(frozen=True)
class Row:
    """One hyper-parameter.

    Attributes:
        name: what it is.
        where: section / equation label in the paper (or "—").
        paper: the paper's value, comparable to what ``get`` returns (SILENT if none);
            ``paper_free`` for the free variant when it differs.
        get: dotted config key, or a function of the run config.
        why: for a KITTI config that departs, or for a value the paper does not give:
            its source or reason.
        demo: why the demo config departs (when it does).
    """

    name: str
    where: str
    paper: Any
    get: str | Callable[[Any], Any]
    why: str = ""
    demo: str = ""
    paper_free: Any = "same"

    def value(self, cfg) -> Any:
        if callable(self.get):
            return self.get(cfg)
        node = cfg
        for part in self.get.split("."):
            node = getattr(node, part)
        return node

    def paper_for(self, variant: str) -> Any:
        return self.paper if variant == "anchor" or self.paper_free == "same" else self.paper_free


def _anchor(name: str) -> Callable[[Any], Any]:
    def get(cfg):
        if cfg.model.variant != "anchor":
            return None
        sizes = {a.class_name: tuple(a.size) for a in cfg.model.anchor_head.anchors}
        return sizes.get(name) if name in cfg.data.classes else None
    return get


def _thresholds(cfg):
    if cfg.model.variant != "anchor":
        return None
    return tuple((a.matched_threshold, a.unmatched_threshold)
                 for a in cfg.model.anchor_head.anchors if a.class_name in cfg.data.classes)


def _augment(cfg):
    a = cfg.data.augment
    return (a.flip, a.rotation and tuple(a.rotation_range), a.scaling and tuple(a.scaling_range),
            cfg.data.sampler.enabled)


PI4 = (-math.pi / 4, math.pi / 4)

ROWS = [
    Row("voxel size (m)", "sec:backbone", (0.05, 0.05, 0.1), "data.voxel_size",
        demo="0.1 m grid on a 40 x 40 m range: CPU budget"),
    Row("voxel input feature", "sec:backbone", 3, "model.backbone.input_channels",
        demo="4: mean x, y, z and intensity (OpenPCDet's), what the demo was measured with"),
    Row("encoder widths", "sec:imp_v2, network", (16, 32, 64, 64),
        "model.backbone.encoder_channels"),
    Row("decoder widths", "sec:imp_v2, network", (64, 64, 32, 16),
        "model.backbone.decoder_channels", paper_free=(128, 128, 128, 128)),
    Row("decoder fusion", "sec:imp_v2, network", "residual", "model.backbone.decoder_fusion",
        paper_free="concat"),
    Row("segmentation focal loss (alpha, gamma)", "eq. eq:fl", (0.25, 2.0),
        lambda c: (c.model.point_head.focal_alpha, c.model.point_head.focal_gamma)),
    Row("segmentation ignore band around GT boxes (m)", "sec:part_formul", (0.0, 0.0, 0.0),
        "model.point_head.gt_extra_width",
        demo="OpenPCDet's 0.2 m band, what the demo was measured with"),
    Row("part-location frame", "sec:part_formul (relative to the object's box, heading and all)",
        "box", "model.point_head.part_frame",
        why="`axis` (heading modulo pi) is an option: it learns the parts on the synthetic "
            "world, not more AP (docs/synthetic-data.md)"),
    Row("part-location loss weight (BCE summed over x, y, z, / N_pos)", "eq. loss:bce, sec:train",
        1.0, "model.loss.part",
        why="OpenPCDet and mmdetection3d average over x, y, z (divide by 3 N_pos): "
            "the same as loss.part 1/3"),
    Row("anchor sizes, Car (l, w, h)", "sec:proposal_gen", (3.9, 1.6, 1.56), _anchor("Car"),
        paper_free=None),
    Row("anchor sizes, Pedestrian", "sec:proposal_gen", (0.8, 0.6, 1.7), _anchor("Pedestrian"),
        paper_free=None, demo="Car only"),
    Row("anchor sizes, Cyclist", "sec:proposal_gen", (1.7, 0.6, 1.7), _anchor("Cyclist"), paper_free=None,
        demo="Car only"),
    Row("anchor rotations (rad)", "sec:proposal_gen", (0.0, 1.5707963),
        lambda c: tuple(c.model.anchor_head.anchors[0].rotations)
        if c.model.variant == "anchor" else None, paper_free=None),
    Row("anchor positions", "sec:proposal_gen (one anchor per BEV pixel)", "cell centres",
        lambda c: "cell centres" if c.model.variant == "anchor" else None, paper_free=None,
        why="OpenPCDet's PartA2.yaml spreads them corner to corner (align_center False)"),
    Row("anchor IoU (pos, neg) per class", "sec:proposal_gen",
        ((0.6, 0.45), (0.5, 0.35), (0.5, 0.35)), _thresholds, paper_free=None,
        demo="Car only: (0.6, 0.45)"),
    Row("anchor box loss weight lambda", "sec:train", 2.0,
        lambda c: c.model.loss.rpn_box if c.model.variant == "anchor" else c.model.loss.point_box),
    Row("direction loss weight beta (inside L_box)", "sec:proposal_gen (L_box)", 0.1,
        lambda c: c.model.loss.rpn_dir if c.model.variant == "anchor" else None, paper_free=None),
    Row("anchor loss normaliser M_pos", "sec:train", "positive anchors of the batch",
        lambda c: "positive anchors of the batch" if c.model.variant == "anchor" else None,
        paper_free=None, why="OpenPCDet normalises per frame, then averages the frames"),
    Row("free proposals: points with seg score >=", "sec:proposal_gen (\"predicted as foreground\")", None,
        lambda c: c.model.proposal.test.score_threshold if c.model.variant == "free" else None,
        paper_free=0.5),
    Row("bin search range S, bin size delta (m)", "eq. eqn:bin-based", SILENT,
        lambda c: (c.model.free_head.loc_scope, c.model.free_head.loc_bin_size)
        if c.model.variant == "free" else None,
        why="PointRCNN's 3 m / 0.5 m"),
    Row("heading bins", "eq. ort_loss", SILENT,
        lambda c: c.model.free_head.num_heading_bins if c.model.variant == "free" else None,
        why="PointRCNN's 12"),
    Row("test proposals kept", "sec:imp_v2, training / inference", 100, "model.proposal.test.post_max"),
    Row("test proposal NMS", "sec:imp_v2, training / inference", 0.7,
        "model.proposal.test.iou_threshold", paper_free=0.85),
    Row("training proposals (NMS, kept)", "—", SILENT,
        lambda c: (c.model.proposal.train.iou_threshold, c.model.proposal.train.post_max),
        why="OpenPCDet's 0.8 / 512", demo="256 kept: CPU budget"),
    Row("RoI-aware pooling grid", "sec:roi, sec:imp_v2", (14, 14, 14), "model.roi_head.pool_size"),
    Row("pooled box", "sec:roi", (0.0, 0.0, 0.0), "model.roi_head.pool_extra_width",
        demo="enlarged by 1.6 x 0.8 x 0.8 m so stage II sees the ground and the rest of a car "
             "longer than its proposal (docs/engine.md)"),
    Row("part aggregation", "sec:refine (Q_roi = [G(Q_part), Q_sem])", "paper",
        "model.roi_head.aggregation",
        demo="sparse_conv: both volumes through SubM branches (mmdetection3d's head), what the "
             "demo was measured with"),
    Row("channels at 7^3", "sec:imp_v2, network", 128,
        lambda c: c.model.roi_head.post_pool_channels[-1], demo="256, with that head"),
    Row("predicted part locations into stage II", "—", SILENT,
        lambda c: "detached",
        why="kept out of stage II's gradient so they stay the supervised estimate (OpenPCDet "
            "lets stage II's gradient through them)"),
    Row("shared FC widths", "—", SILENT, lambda c: tuple(c.model.roi_head.shared_fc),
        why="mmdetection3d's 512 x 3 (OpenPCDet 256 x 2)", demo="256 x 3: CPU budget"),
    Row("RoIs sampled per frame, fg fraction, fg IoU", "sec:imp_v2, training / inference",
        (128, 0.5, 0.55),
        lambda c: (c.model.roi_head.roi_per_image, c.model.roi_head.fg_fraction,
                   c.model.roi_head.fg_iou), demo="64 RoIs: CPU budget"),
    Row("IoU score soft label (0 below, 1 above)", "eq. iou_cls", (0.25, 0.75),
        lambda c: (c.model.roi_head.score_iou_lo, c.model.roi_head.score_iou_hi)),
    Row("scoring", "eq. iou_cls", "iou", "model.roi_head.score_type"),
    Row("final NMS", "sec:imp_v2, training / inference", 0.01, "model.roi_head.nms_threshold"),
    Row("optimizer", "sec:imp_v2, training / inference", "adam", "train.optimizer",
        why="decoupled weight decay (AdamW) as OpenPCDet's adam_onecycle: with the L2 form "
            "stage II made its proposals worse (docs/engine.md)",
        demo="AdamW too (with Adam + L2 the demo's AP was 40.3 against 52.7)"),
    Row("weight decay", "—", SILENT, "train.weight_decay", why="OpenPCDet's 0.01"),
    Row("learning rate, schedule", "sec:imp_v2, training / inference", (0.001, "cosine"),
        lambda c: (c.train.lr, c.train.schedule),
        demo="0.003 with a 20-step warm-up: 360 steps of 2 frames"),
    Row("batch size, epochs", "sec:imp_v2, training / inference", (6, 50),
        lambda c: (c.train.batch_size, c.train.epochs), demo="batch 1, 3 epochs: CPU budget"),
    Row("augmentation (flip, rotation, scaling, GT sampling)", "sec:imp_v2, training / inference",
        (True, PI4, (0.95, 1.05), True), _augment),
]


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-9)
    return a == b


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:g}" if abs(v - round(v, 4)) < 1e-9 else f"{v:.4f}"
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)


def load_configs() -> dict[str, Any]:
    sys.path.insert(0, str(ROOT))
    from parta2.engine.config import load_config

    return {k: load_config(p) for k, p in CONFIGS.items()}


def check(rows: list[Row], cfgs: dict[str, Any]) -> list[str]:
    """Rows that break the rules: a KITTI departure or a silent-paper value without a why,
    a demo departure from the paper without a demo note."""
    bad = []
    for r in rows:
        for variant in ("anchor", "free"):
            paper, got = r.paper_for(variant), r.value(cfgs[variant])
            if paper is None or got is None:
                if got is not None and not r.why:
                    bad.append(f"{r.name}: the paper is silent; say where {got!r} comes from")
                continue
            if not _close(paper, got) and not r.why:
                bad.append(f"{r.name}: parta2_{variant}_kitti has {got!r}, the paper {paper!r}")
        paper, got = r.paper_for("anchor"), r.value(cfgs["demo"])
        if paper is not None and got is not None and not _close(paper, got) and not r.demo:
            bad.append(f"{r.name}: the demo has {got!r}, the paper {paper!r}, no demo note")
    return bad


def _paper_text(r: Row) -> str:
    a, f = r.paper_for("anchor"), r.paper_for("free")
    if a is None and f is None:
        return "silent"
    if a is None:
        return f"{_fmt(f)} (free)"
    if f is None or _close(a, f):
        return _fmt(a)
    return f"{_fmt(a)} anchor, {_fmt(f)} free"


def table(rows: list[Row], cfgs: dict[str, Any]) -> str:
    lines = ["| hyper-parameter | paper | paper's value | anchor KITTI | free KITTI | demo | "
             "sources, departures and why |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        cells, notes = [], []
        for variant in ("anchor", "free"):
            paper, got = r.paper_for(variant), r.value(cfgs[variant])
            mark = ""
            if paper is not None and got is not None and not _close(paper, got):
                mark = " **≠**"
            cells.append(_fmt(got) + mark)
        paper_txt = _paper_text(r)
        demo_v = r.value(cfgs["demo"])
        paper_a = r.paper_for("anchor")
        demo_txt = _fmt(demo_v)
        if paper_a is not None and demo_v is not None and not _close(paper_a, demo_v):
            demo_txt += " (demo-only)"
            notes.append(f"demo: {r.demo}")
        if r.why:
            notes.insert(0, r.why)
        lines.append(f"| {r.name} | {r.where} | {paper_txt} | {cells[0]} | {cells[1]} | "
                     f"{demo_txt} | {'; '.join(notes)} |")
    return "\n".join(lines)


def render() -> str:
    cfgs = load_configs()
    bad = check(ROWS, cfgs)
    if bad:
        raise SystemExit("docs/hyperparameters.py: " + "\n".join(bad))
    return table(ROWS, cfgs)


def section(text: str) -> str:
    """The generated part of docs/decisions.md (between the markers)."""
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip()


if __name__ == "__main__":
    out = render()
    if "--write" in sys.argv[1:]:
        doc = DOC.read_text()
        head, rest = doc.split(BEGIN, 1)
        DOC.write_text(head + BEGIN + "\n" + out + "\n" + END + rest.split(END, 1)[1])
        print(f"wrote {DOC}")
    else:
        print(out)
