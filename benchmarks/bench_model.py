"""Benchmark: Part-A² stage I at the full KITTI config, per module, on CPU.

    .venv/bin/python benchmarks/bench_model.py [--runs 3] [--threads 2] [--variant anchor|free|both]
                                               [--skip-rpn-variants] [--json OUT]

Input: one frame of the synthetic 64-beam world (``parta2.data.synthetic.simulate_frame``,
seed 0), the points within +-45 deg of the x axis, voxelised with the KITTI grid
(0.05 x 0.05 x 0.1 m, 1408 x 1600 x 40): ~18 000 voxels at test (cap 40 000) and
16 000 in training (the training cap). Models: ``configs/parta2_{anchor,free}_kitti.yaml``
(3 classes), stage I only.

Figures (medians of ``--runs`` runs after one warm-up):

* ``forward``: eval mode, ``no_grad``, batch -> stage-I detections, split into
  backbone 3D (sparse UNet), point head, BEV encoder (z-down sparse conv +
  densify), RPN 2D, anchor head (1x1 convs + decoding) or free head (MLP +
  decoding), proposal layer (top-k + rotated NMS).
* ``train_step``: train mode, forward (with targets and losses) + backward.
* ``rpn_variants`` (anchor): the 2D RPN alone on the (1, 256, 200, 176) BEV map,
  forward, fp32 vs ``channels_last`` vs bf16 autocast vs both; bf16 pays off only on
  CPUs with AMX / AVX512-BF16 (reported from /proc/cpuinfo).
* ``params``: parameter counts of the proposal heads, to compare with the paper's
  Table 9, tab:exp_params (anchor head 4 648 588 for 1 class / 4 662 952 for 3; free head
  1 775 269 / 1 775 527).

The machine may be shared: the 1-minute load average before and after is
recorded; timings under load are noisy. ``main()`` returns the figures as a flat dict
(keys joined by '/') and prints them as nested JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from parta2.config import from_dict, load_yaml  # noqa: E402
from parta2.data.config import DataConfig  # noqa: E402
from parta2.data.pipeline import collate  # noqa: E402
from parta2.model.builder import build_model  # noqa: E402
from parta2.model.config import ModelConfig  # noqa: E402
from parta2.model.parta2 import PartA2  # noqa: E402
from parta2.structures import Batch, Frame  # noqa: E402

CLASSES = ["Car", "Pedestrian", "Cyclist"]
PAPER_PARAMS = {"anchor": {1: 4648588, 3: 4662952}, "free": {1: 1775269, 3: 1775527}}


# ----------------------------------------------------------------------------- input


def kitti_frames(seed: int = 0, half_fov_deg: float = 45.0) -> tuple[Frame, DataConfig]:
    """A simulated frame (points within +-half_fov of +x, its target-class GT) and the KITTI data config."""
    from parta2.data.synthetic import simulate_frame

    sim = simulate_frame(seed=seed)
    pts = sim.points
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    names = [o.type for o in sim.labelled]
    keep = np.array([n in CLASSES for n in names], bool)
    boxes = sim.boxes[keep].astype(np.float32)
    labels = np.array([CLASSES.index(n) + 1 for n, k in zip(names, keep) if k], np.int64)
    frame = Frame(frame_id=f"{seed:06d}", points=pts[np.abs(az) < half_fov_deg].astype(np.float32),
                  gt_boxes=boxes, gt_labels=labels,
                  gt_names=np.asarray([CLASSES[k - 1] for k in labels], dtype="<U16"))
    cfg = load_yaml(ROOT / "configs" / "parta2_anchor_kitti.yaml")["data"]
    data_cfg = DataConfig(**{k: v for k, v in cfg.items() if k in ("classes", "max_points_per_voxel",
                                                                    "max_voxels_train", "max_voxels_test")},
                          point_cloud_range=tuple(cfg["point_cloud_range"]), voxel_size=tuple(cfg["voxel_size"]),
                          fov_crop=False)
    return frame, data_cfg


def kitti_model(variant: str, classes: list[str] | None = None) -> PartA2:
    raw = load_yaml(ROOT / "configs" / f"parta2_{variant}_kitti.yaml")["model"]
    raw["stage_one_only"] = True
    return build_model(from_dict(ModelConfig, raw), classes or CLASSES)


# ----------------------------------------------------------------------------- timing


def _median(fn, runs: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


class _Stopwatch:
    """Accumulates wall time per module name across forward passes (via forward hooks)."""

    def __init__(self, modules: dict[str, torch.nn.Module]):
        self.t: dict[str, list[float]] = {k: [] for k in modules}
        self._start: dict[str, float] = {}
        self.handles = []
        for name, m in modules.items():
            self.handles.append(m.register_forward_pre_hook(self._pre(name)))
            self.handles.append(m.register_forward_hook(self._post(name)))

    def _pre(self, name):
        def hook(*_):
            self._start[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(*_):
            self.t[name].append(time.perf_counter() - self._start[name])
        return hook

    def reset(self):
        for v in self.t.values():
            v.clear()

    def remove(self):
        for h in self.handles:
            h.remove()


def _per_module(watch: _Stopwatch) -> dict[str, float]:
    """Median per-call time of each watched module (the warm-up call dropped; unused ones left out)."""
    return {k: statistics.median(v[1:]) if len(v) > 1 else v[0] for k, v in watch.t.items() if v}


def _log(msg: str) -> None:
    print(f"[bench_model] {msg}", file=sys.stderr, flush=True)


def _decode_time(model: PartA2, batch: Batch, runs: int) -> float:
    """Median time of the head's box decoding alone (part of the head figure)."""
    with torch.no_grad():
        unet = model.backbone(batch.voxel_features, batch.voxel_coords, batch.spatial_shape, batch.batch_size)
        pts = model.point_head(unet.point_features, batch.voxel_centers, batch.voxel_coords[:, 0])
        if model.cfg.variant == "anchor":
            spatial = model.rpn(model.bev(unet.encoded))
            preds = model.anchor_head(spatial)
            anchors = model.anchor_head.anchors(spatial, batch.point_cloud_range)
            return _median(lambda: model.anchor_head.decode(preds, anchors), runs)
        preds = model.free_head(pts.features)
        return _median(lambda: model.free_head.decode(preds, pts), runs)


def bench_variant(variant: str, frame: Frame, data_cfg: DataConfig, runs: int) -> dict:
    torch.manual_seed(0)
    model = kitti_model(variant)
    eval_batch = collate([frame], data_cfg, training=False)
    train_batch = collate([frame], data_cfg, training=True, generator=torch.Generator().manual_seed(0))
    parts = {"backbone_3d": model.backbone, "point_head": model.point_head,
             "proposal_layer": model.proposal_layer}
    if variant == "anchor":
        parts.update(bev_encoder=model.bev, rpn_2d=model.rpn, anchor_head_convs=model.anchor_head)
    else:
        parts.update(free_head_mlp=model.free_head)
    watch = _Stopwatch(parts)

    model.eval()

    def fwd():
        with torch.no_grad():
            return model(eval_batch)

    watch.reset()
    total = _median(fwd, runs)
    per_module = _per_module(watch)
    per_module["head_decode"] = _decode_time(model, eval_batch, runs)
    dets = fwd()

    model.train()
    opt_params = [p for p in model.parameters() if p.requires_grad]

    def step():
        for p in opt_params:
            p.grad = None
        losses = model(train_batch)
        losses.total.backward()

    watch.reset()
    train_total = _median(step, runs)
    train_fwd = _per_module(watch)
    watch.remove()

    def fwd_train():
        with torch.no_grad():
            model(train_batch)

    return {
        "voxels_test": int(eval_batch.voxel_coords.shape[0]),
        "voxels_train": int(train_batch.voxel_coords.shape[0]),
        "forward_ms": round(total * 1e3, 1),
        "forward_per_module_ms": {k: round(v * 1e3, 1) for k, v in per_module.items()},
        "train_step_ms": round(train_total * 1e3, 1),
        "train_forward_per_module_ms": {k: round(v * 1e3, 1) for k, v in train_fwd.items()},
        "train_forward_only_ms": round(_median(fwd_train, max(1, runs - 1)) * 1e3, 1),
        "proposals": int(dets[0].proposals.shape[0]),
    }


def cpu_flags() -> dict:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    flags = set()
    model_name = ""
    for line in text.splitlines():
        if line.startswith("flags") and not flags:
            flags = set(line.split(":", 1)[1].split())
        if line.startswith("model name") and not model_name:
            model_name = line.split(":", 1)[1].strip()
    return {"model": model_name, **{f: f in flags for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16",
                                                             "amx_tile", "amx_int8")}}


def bench_rpn_variants(runs: int) -> dict:
    """The 2D RPN alone on the KITTI BEV map, forward, four layouts/precisions."""
    torch.manual_seed(0)
    model = kitti_model("anchor")
    rpn = model.rpn.eval()
    bev = torch.zeros(1, 256, 200, 176)
    mask = torch.rand(1, 1, 200, 176) < 0.15  # ~15 % of the BEV cells hold voxels on KITTI
    bev = torch.where(mask, torch.randn(1, 256, 200, 176).abs(), bev)
    out = {}
    ref = None
    for name, cl, bf16 in (("fp32", False, False), ("channels_last", True, False), ("bf16", False, True),
                           ("channels_last_bf16", True, True)):
        rpn.channels_last, rpn.bf16_autocast = cl, bf16
        if cl:
            rpn.to(memory_format=torch.channels_last)
        else:
            rpn.to(memory_format=torch.contiguous_format)
        with torch.no_grad():
            t = _median(lambda: rpn(bev), runs)
            y = rpn(bev)
        ref = y if ref is None else ref
        err = float((y - ref).abs().max() / ref.abs().max().clamp(min=1e-12))
        out[name] = {"ms": round(t * 1e3, 1), "max_rel_err_vs_fp32": round(err, 4)}
    rpn.channels_last, rpn.bf16_autocast = False, False
    return out


def _count(*modules) -> int:
    return sum(p.numel() for m in modules if m is not None for p in m.parameters())


def param_counts() -> dict:
    """Parameters of the proposal heads (paper Table 9, tab:exp_params) and of the whole stage I."""
    out = {}
    for k, classes in ((1, ["Car"]), (3, CLASSES)):
        a = kitti_model("anchor", classes)
        f = kitti_model("free", classes)
        out[f"anchor_{k}cls"] = {
            "rpn_2d_plus_anchor_convs": _count(a.rpn, a.anchor_head),
            "bev_conv_plus_rpn_2d_plus_anchor_convs": _count(a.bev, a.rpn, a.anchor_head),
            "anchor_convs_only": _count(a.anchor_head),
            "stage_one_total": _count(a),
            "paper_table10": PAPER_PARAMS["anchor"][k],
        }
        dec = [f.backbone.up4, f.backbone.up3, f.backbone.up2, f.backbone.up1]
        out[f"free_{k}cls"] = {
            "box_mlp_plus_seg": _count(f.free_head, f.point_head.seg),
            "decoder_128_plus_heads": _count(*dec, f.free_head, f.point_head),
            "stage_one_total": _count(f),
            "paper_table10": PAPER_PARAMS["free"][k],
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; ``argv`` are command-line flags (None: defaults, as ``run_all.py`` calls it)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variant", choices=["anchor", "free", "both"], default="both")
    p.add_argument("--skip-rpn-variants", action="store_true")
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args([] if argv is None else argv)
    torch.set_num_threads(args.threads)
    result: dict = {"threads": args.threads, "runs": args.runs, "load_before": os.getloadavg()[0],
                    "cpu": cpu_flags(), "torch": torch.__version__}
    result["params"] = param_counts()
    frame, data_cfg = kitti_frames()
    for v in (["anchor", "free"] if args.variant == "both" else [args.variant]):
        _log(f"{v} ...")
        result[v] = bench_variant(v, frame, data_cfg, args.runs)
        _log(f"{v}: {result[v]}")
    if not args.skip_rpn_variants:
        _log("rpn variants ...")
        result["rpn_variants"] = bench_rpn_variants(args.runs)
    result["load_after"] = os.getloadavg()[0]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return flatten(result)


def flatten(tree: dict, prefix: str = "") -> dict:
    """Nested figures -> one level, keys joined by '/' (``run_all.py`` tabulates one level)."""
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "/"))
        else:
            out[key] = v
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
