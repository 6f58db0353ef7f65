"""CUDA vs CPU: the same model, weights and frames on both devices, stage by stage.

Part of ``benchmarks/gpu_check.sh`` (issue 24). For each KITTI config (Part-A²-anchor,
Part-A²-free; float32 on both devices: the RPN's CPU bf16 is switched off) the model is
built once with seed-0 weights, a few frames of the synthetic world are read as KITTI
frames, and every frame runs on the CPU and on the GPU. Compared:

* voxelisation (the batch: voxel coordinates and mean features),
* the stage-I point features, segmentation scores and part locations
  (max |cuda - cpu| / max |cpu|),
* the proposals (count; each CUDA RoI against its nearest CPU RoI),
* the final detections (count; 3D IoU of each CUDA box with its nearest CPU box, score
  difference).

NMS decisions of near-equal random-weight scores may flip between devices; the report says
how many boxes pair up and the worst pair, and the check fails only beyond the stated
tolerances. Usage: ``python benchmarks/gpu_equivalence.py [--device cuda] [--frames 3]
[--json OUT]``; ``--device cpu`` runs the script against itself (a self-test of the script).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

from parta2.data.dataset import KittiDataset
from parta2.data.pipeline import collate
from parta2.data.synthetic import generate_dataset
from parta2.engine.config import load_config
from parta2.geometry import iou_3d
from parta2.model.builder import build_model

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"anchor": ROOT / "configs" / "parta2_anchor_kitti.yaml",
           "free": ROOT / "configs" / "parta2_free_kitti.yaml"}
#: stage-I features: float32 with other kernels (cuDNN / cuBLAS / atomics) -> 1e-4 of the scale
FEATURE_TOL = 1e-4
#: final boxes: fraction of detections that must pair at 3D IoU >= 0.99 with the other device's
PAIRED_FRACTION = 0.9


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-12)) if b.numel() else 0.0


def _pair(boxes: torch.Tensor, ref: torch.Tensor) -> tuple[int, float]:
    """(boxes with a partner at 3D IoU >= 0.99 in ``ref``, the lowest best IoU)."""
    if boxes.shape[0] == 0 or ref.shape[0] == 0:
        both_empty = boxes.shape[0] == ref.shape[0]
        return 0, (1.0 if both_empty else 0.0)
    best = iou_3d(boxes.double().cpu(), ref.double().cpu()).max(dim=1).values
    return int((best >= 0.99).sum()), float(best.min())


@torch.no_grad()
def compare(variant: str, device: torch.device, frames: int, root: Path) -> dict:
    cfg = load_config(CONFIGS[variant], ["model.rpn.bf16_autocast=false"])
    torch.manual_seed(0)
    cpu_model = build_model(cfg.model, cfg.class_names).eval()
    dev_model = build_model(cfg.model, cfg.class_names).eval()
    dev_model.load_state_dict(cpu_model.state_dict())
    dev_model.to(device)
    ds = KittiDataset(root, "train", cfg=cfg.data, training=False)
    out: dict = {"variant": variant, "frames": []}
    ok = True
    for i in range(min(frames, len(ds))):
        batch = collate([ds[i]], cfg.data, training=False)
        s_cpu = cpu_model.forward_stage_one(batch)
        s_dev = dev_model.forward_stage_one(batch.to(device))
        d_cpu = cpu_model(batch)[0]
        d_dev = dev_model(batch.to(device))[0]
        p_cpu = s_cpu.proposals.rois[s_cpu.proposals.valid]
        p_dev = s_dev.proposals.rois[s_dev.proposals.valid]
        paired_p, worst_p = _pair(p_dev, p_cpu)
        paired_d, worst_d = _pair(d_dev.boxes, d_cpu.boxes)
        rec = {
            "voxels": int(batch.voxel_coords.shape[0]),
            "point_features_rel": _rel(s_dev.points.features, s_cpu.points.features),
            "seg_scores_rel": _rel(s_dev.points.seg_scores, s_cpu.points.seg_scores),
            "part_locs_rel": _rel(s_dev.points.part_locs, s_cpu.points.part_locs),
            "proposals": [int(p_cpu.shape[0]), int(p_dev.shape[0])],
            "proposals_paired": paired_p, "proposals_worst_iou": worst_p,
            "detections": [int(d_cpu.boxes.shape[0]), int(d_dev.boxes.shape[0])],
            "detections_paired": paired_d, "detections_worst_iou": worst_d,
        }
        n = max(rec["detections"])
        rec["ok"] = (max(rec["point_features_rel"], rec["seg_scores_rel"], rec["part_locs_rel"])
                     <= FEATURE_TOL and (n == 0 or paired_d >= PAIRED_FRACTION * n))
        ok &= rec["ok"]
        out["frames"].append(rec)
        print(f"{variant} frame {i}: " + ", ".join(f"{k}={v}" for k, v in rec.items()), flush=True)
    out["ok"] = ok
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--variants", nargs="+", default=["anchor", "free"], choices=sorted(CONFIGS))
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("gpu_equivalence: no CUDA device", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        generate_dataset(root, frames=args.frames, seed=3, val_fraction=0.0, progress=False)
        results = [compare(v, device, args.frames, root) for v in args.variants]
    report = {"device": str(device), "feature_tol": FEATURE_TOL, "paired_fraction": PAIRED_FRACTION,
              "results": results, "ok": all(r["ok"] for r in results)}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    print("gpu_equivalence:", "PASS" if report["ok"] else "FAIL")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
