"""``parta2 detect``: a checkpoint's detections on point-cloud files.

``parta2 detect --checkpoint CKPT FILE... --out DIR [--calib FILE] [--format
kitti|json]`` reads .bin/.npy/.pcd files (``parta2.data.pointcloud_io``) and
writes one file per input named after it: a KITTI result file
(camera frame; needs ``--calib``) or JSON (LiDAR frame:
``engine.inference.detections_to_json``). Asked for KITTI without a calibration
it writes JSON and says so.
"""

from __future__ import annotations

import json
from pathlib import Path

from parta2.data.kitti import DEFAULT_IMAGE_SIZE, read_calib, write_label
from parta2.data.kitti.frame import detections_to_kitti
from parta2.data.pointcloud_io import read_points
from parta2.engine.inference import Detector, detections_to_json


def _output_names(inputs: list[Path]) -> list[str]:
    """One output stem per input: the file stem, or ``stem_ext`` where stems collide."""
    stems = [p.stem for p in inputs]
    return [s if stems.count(s) == 1 else f"{s}_{p.suffix.lstrip('.')}" for s, p in zip(stems, inputs)]


def detect_from_args(args) -> int:
    """``parta2 detect`` (arguments: see ``parta2.cli.build_parser``)."""
    inputs = [Path(p) for p in args.inputs]
    for p in inputs:
        if not p.is_file():
            raise FileNotFoundError(f"no such point-cloud file: {p}")
    detector = Detector.from_checkpoint(args.checkpoint, device=args.device)
    calib = read_calib(args.calib) if args.calib else None
    fmt = args.format
    if fmt == "kitti" and calib is None:
        print("parta2 detect: no --calib given, so KITTI camera-frame labels cannot be written; "
              "writing LiDAR-frame JSON instead")
        fmt = "json"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for path, stem in zip(inputs, _output_names(inputs)):
        det = detector.detect(read_points(path), calib=calib, frame_id=stem)
        total += len(det)
        if fmt == "kitti":
            target = out / f"{stem}.txt"
            write_label(target, detections_to_kitti(det, calib, tuple(DEFAULT_IMAGE_SIZE)))
        else:
            target = out / f"{stem}.json"
            target.write_text(json.dumps(detections_to_json(det, str(path)), indent=1))
        print(f"{path}: {len(det)} detections -> {target}")
    print(f"{len(inputs)} file(s), {total} detections, written to {out}")
    return 0
