"""Benchmark of the exported detector: eager torch, the torch.export program, ONNX Runtime
and OpenVINO (and, asked for, torch.compile), side by side, at 1 and 2 threads.

The model is ``configs/parta2_anchor_kitti.yaml`` (KITTI scale; ``--config
configs/parta2_free_kitti.yaml`` for Part-A2-free) with random weights (seed 0, BN statistics
from one eval pass on the warm-up frame so that activations have a trained model's scale;
scores thresholded at 0 so that every stage works at full size: 100 RoIs, 100 detections
at most), or ``--checkpoint`` a trained one. Input: frames of the synthetic 64-beam world
cropped to the camera's field of view as KITTI frames are (the exported graph has no
calibration input; the crop is done before, as ``ExportedDetector`` does), points (N, 4).

Each backend runs the same frames after one warm-up; the figure is the median ms/frame of
the whole graph (range crop, voxelisation, both stages, NMS), the points already in memory.
Every backend's detections are compared with eager torch's (count, 3D IoU >= 0.999,
|score| <= 1e-4, labels; ``parta2.export.compare``): ``agree_<backend>`` is the share of
frames that match box for box, ``boxes_matched_<backend>`` the share of boxes.

Usage: ``python benchmarks/bench_export.py [--config CFG] [--checkpoint CKPT] [--frames 5] [--varied]
[--threads 1 2] [--backends eager compile torch-export onnxruntime openvino]``.
A backend whose runtime is not installed is skipped (``pip install -e ".[deploy]"``).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
import time
from pathlib import Path

from parta2.machine import apply_openmp_policy

apply_openmp_policy()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from parta2.engine.config import load_config  # noqa: E402
from parta2.engine.inference import Detector  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "parta2_anchor_kitti.yaml"
BACKENDS = ["eager", "compile", "torch-export", "onnxruntime", "openvino"]
DEFAULT_BACKENDS = ["eager", "torch-export", "onnxruntime", "openvino"]


def _frames(n: int, cfg, varied: bool = False) -> list[np.ndarray]:
    """``n`` simulated frames (full 64-beam sweeps; ``varied``: after the warm-up frame,
    one of 40 points, then 16, 32 and 64 beams in turn)."""
    from parta2.data.pipeline import fov_mask
    from parta2.data.synthetic.simulate import simulate_frame

    out = []
    for i in range(n):
        beams = [16, 32, 64][i % 3] if varied and i > 1 else 64
        f = simulate_frame(seed=11, index=i, beams=beams)
        pts = f.points
        if varied and i == 1:
            pts = pts[np.random.default_rng(0).choice(len(pts), 40, replace=False)]
        if cfg.data.fov_crop:
            pts = pts[fov_mask(pts, f.calib, f.image_size)]
        out.append(np.ascontiguousarray(pts, dtype=np.float32))
    return out


def _runner(name: str, det: Detector, files: dict, threads: int):
    """(callable points -> (boxes, scores, labels)) of a backend at ``threads``."""
    if name in ("eager", "compile"):
        model = det.model
        if name == "compile":
            model = torch.compile(model, dynamic=True)

        def run(pts):
            d = model(_ref_batch(det, pts))[0]
            return d.boxes, d.scores, d.labels
        return run
    from parta2.export.runtime import _Runner

    path = files["torch-export" if name == "torch-export" else "onnx"]
    return _Runner(path, "torch" if name == "torch-export" else name, threads)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--checkpoint", default=None, help="a trained parta2 checkpoint (else random)")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--backends", nargs="+", default=DEFAULT_BACKENDS, choices=BACKENDS,
                    help="compile: torch.compile(dynamic=True) of the eager model (not by default)")
    ap.add_argument("--keep", default=None, help="folder to keep the exported files in")
    ap.add_argument("--varied", action="store_true",
                    help="frames of varied size (40 points, 16/32/64 beams) for the comparison")
    args = ap.parse_args(argv or [])
    from parta2.engine.build import model_from_checkpoint
    from parta2.engine.precise_bn import calibrate_bn_in_eval
    from parta2.export.compare import box_counts
    from parta2.export.exporter import export_detector
    from parta2.model.builder import build_model as build_parta2
    from parta2.sparse.backend import set_gemm_precision

    if args.checkpoint:
        model, cfg = model_from_checkpoint(args.checkpoint, "cpu")
    else:
        cfg = load_config(args.config, ["model.roi_head.score_threshold=0.0",
                                        "model.proposal.test.score_threshold=0.0"])
        torch.manual_seed(0)
        model = build_parta2(cfg.model, cfg.class_names)
    # the exported graph computes in float32 (the gather engine), so does the eager reference
    set_gemm_precision(model, "float32")
    det = Detector(model.eval(), cfg)
    frames = _frames(args.frames + 1, cfg, args.varied)
    if not args.checkpoint:  # else activations shrink to ~1e-7 and every score ties at 0.5
        calibrate_bn_in_eval(model, lambda: det.detect(frames[0]))
    result: dict = {"points_per_frame": int(statistics.median(len(p) for p in frames))}
    have = {"onnxruntime": ["onnxruntime", "onnx", "onnxscript"],
            "openvino": ["openvino", "onnx", "onnxscript"]}
    backends = [b for b in args.backends
                if all(importlib.util.find_spec(m) for m in have.get(b, []))]
    for b in set(args.backends) - set(backends):
        print(f"{b}: not installed, skipped")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        files = {}
        for fmt, suffix in (("torch-export", ".pt2"), ("onnx", ".onnx")):
            wanted = (fmt == "torch-export" and "torch-export" in backends) or (
                fmt == "onnx" and {"onnxruntime", "openvino"} & set(backends))
            if wanted:
                t0 = time.perf_counter()
                files[fmt] = export_detector(det.model, cfg, fmt, folder / f"model{suffix}")
                result[f"export_s_{fmt}"] = time.perf_counter() - t0
                result[f"file_mb_{fmt}"] = files[fmt].stat().st_size / 2**20
                print(f"exported {fmt}: {result[f'export_s_{fmt}']:.0f} s, "
                      f"{result[f'file_mb_{fmt}']:.0f} MB", flush=True)
        torch.set_num_threads(max(args.threads))
        with torch.no_grad():
            refs = [det.model(_ref_batch(det, p))[0] for p in frames[1:]]
        threads_before = torch.get_num_threads()
        for n in args.threads:
            torch.set_num_threads(n)
            for b in backends:
                run = _runner(b, det, files, n)
                times, agree, boxes, total = [], 0, 0, 0
                with torch.no_grad():
                    run(frames[0])  # warm-up (compile: the compilation)
                    for pts, ref in zip(frames[1:], refs):
                        t0 = time.perf_counter()
                        out = run(pts)
                        times.append(1000 * (time.perf_counter() - t0))
                        matched, larger = box_counts(ref, *out)
                        agree += matched == larger == len(ref.boxes)
                        boxes += matched
                        total += larger
                ms = statistics.median(times)
                result[f"ms_per_frame_{b}_t{n}"] = ms
                result[f"agree_{b}"] = agree / len(refs)
                result[f"boxes_matched_{b}"] = boxes / max(total, 1)
                print(f"{b:>13}, {n} thread(s): {ms:8.0f} ms/frame (frames {len(times)}, "
                      f"agree {agree}/{len(refs)}, boxes matched {boxes}/{total})", flush=True)
        torch.set_num_threads(threads_before)
    for k, v in result.items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    return result


def _ref_batch(det: Detector, pts: np.ndarray):
    from parta2.data.pipeline import collate, crop_frame
    from parta2.structures import Frame

    frame = Frame(frame_id="", points=pts, calib=None, image_size=(375, 1242))
    return collate([crop_frame(frame, det.cfg.data, False)], det.cfg.data, False)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
