"""``parta2 detect``: a checkpoint's detections on point-cloud files.

``parta2 detect --checkpoint CKPT INPUT... --out DIR [--calib FILE] [--format
kitti|json]`` reads .bin/.npy/.pcd files (``parta2.data.pointcloud_io``; an
INPUT that is a folder stands for the point files directly inside it, sorted)
and writes one file per input named after it: a KITTI result file
(camera frame; needs ``--calib``) or JSON (LiDAR frame:
``engine.inference.detections_to_json``). Asked for KITTI without a calibration
it writes JSON and says so. Every input, the calibration and ``--out`` are
checked before the checkpoint is loaded. Point files are read with ``--point-dims``
values per ``.bin`` point and their intensities divided by ``--intensity-max`` (defaults:
the checkpoint's ``data.point_dims`` and ``data.intensity_max``; a file that does not fit
them is refused, naming the flag). Dropped NaN/inf points and the reason
for 0 detections (empty cloud, no point in range, ...) are printed to stderr as
``parta2 detect: warning: FILE: ...``.
"""

from __future__ import annotations

import errno
import json
import sys
import warnings
from pathlib import Path

from parta2.cli import UsageError
from parta2.data.kitti import DEFAULT_IMAGE_SIZE, read_calib, write_label
from parta2.data.kitti.frame import detections_to_kitti
from parta2.data.pointcloud_io import SUPPORTED_SUFFIXES, read_points
from parta2.engine.inference import Detector, DetectWarning, detections_to_json
from parta2.errors import DataFormatError


def _output_names(inputs: list[Path]) -> list[str]:
    """One output stem per input: the file stem, or ``stem_ext`` where stems collide."""
    stems = [p.stem for p in inputs]
    names = [s if stems.count(s) == 1 else f"{s}_{p.suffix.lstrip('.')}"
             for s, p in zip(stems, inputs)]
    for i, name in enumerate(names):
        if name in names[:i]:
            first = inputs[names.index(name)]
            raise UsageError(f"inputs {first} and {inputs[i]} would both write {name}.* in --out "
                             "(give each file once; rename one of same-named files)")
    return names


def expand_inputs(args_inputs: list[str]) -> list[Path]:
    """The point-cloud files named by the INPUT arguments: files as given, folders expanded
    to the ``.bin``/``.npy``/``.pcd`` files directly inside them (sorted by name).

    Raises:
        FileNotFoundError: an input does not exist.
        DataFormatError: a file of another format, or a folder holding no point files.
    """
    files: list[Path] = []
    for text in args_inputs:
        p = Path(text)
        if p.is_dir():
            found = sorted(q for q in p.iterdir()
                           if q.is_file() and q.suffix.lower() in SUPPORTED_SUFFIXES)
            if not found:
                raise DataFormatError(f"{p}: folder holds no point-cloud files "
                                      f"({', '.join(SUPPORTED_SUFFIXES)})")
            files += found
        elif not p.is_file():
            raise FileNotFoundError(errno.ENOENT, "no such point-cloud file", str(p))
        elif p.suffix.lower() not in SUPPORTED_SUFFIXES:
            raise DataFormatError(f"{p}: unsupported point-cloud format {p.suffix!r} "
                                  f"(expected one of {', '.join(SUPPORTED_SUFFIXES)})")
        else:
            files.append(p)
    return files


def _warn(path: Path, message: str, stem: str | None = None) -> None:
    """``parta2 detect: warning: PATH: message`` on stderr (a frame-id prefix becomes PATH)."""
    for prefix in (f"{path}: ", f"{stem}: " if stem else None):
        if prefix and message.startswith(prefix):
            message = message[len(prefix):]
            break
    print(f"parta2 detect: warning: {path}: {message}", file=sys.stderr, flush=True)


def _detect_one(detector: Detector, path: Path, stem: str, calib,
                point_dims: int | None = None, intensity_max: float | None = None):
    """Detections of one file; its warnings (dropped points, why 0) printed to stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        points = read_points(path, point_dims, intensity_max)
    notes = [w for w in caught if issubclass(w.category, UserWarning)]
    for w in notes:
        _warn(path, str(w.message))
    for w in caught:
        if w not in notes:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        det = detector.detect(points, calib=calib, frame_id=stem)
    for w in caught:
        if not issubclass(w.category, DetectWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        elif len(points) == 0 and "0 detections" in str(w.message):
            why = "every point has NaN/inf coordinates" if notes else "the file holds no points"
            _warn(path, f"0 detections: {why}")
        else:
            _warn(path, str(w.message), stem)
    return det


def _load_detector(args) -> Detector:
    """A checkpoint on torch, or an exported file (.onnx / .pt2) on ``--backend``."""
    path = Path(args.checkpoint)
    backend = getattr(args, "backend", None)
    if path.suffix in (".onnx", ".pt2"):
        from parta2.export.runtime import ExportedDetector, runtime_available

        if getattr(args, "sparse_gemm", None):
            raise UsageError(f"--sparse-gemm applies to checkpoints; {path.name} is an exported "
                             "file (its precision was fixed when it was exported)")
        backend = backend or ("torch" if path.suffix == ".pt2" else "onnxruntime")
        if (path.suffix == ".pt2") != (backend == "torch"):
            raise UsageError(f"--backend {backend} cannot run {path.name}: .onnx files run on "
                             "onnxruntime or openvino, .pt2 files on torch")
        if not runtime_available(backend):
            raise UsageError(f"--backend {backend} is not installed: pip install "
                             "'parta2[deploy]'")
        return ExportedDetector(path, backend, getattr(args, "threads", None))
    if backend not in (None, "torch"):
        raise UsageError(f"--backend {backend} runs exported files (parta2 export writes "
                         f"them); {path.name} is a checkpoint")
    return Detector.from_checkpoint(args.checkpoint, device=args.device,
                                    sparse_gemm=getattr(args, "sparse_gemm", None))


def detect_from_args(args) -> int:
    """``parta2 detect`` (arguments: see ``parta2.cli.build_parser``)."""
    inputs = expand_inputs(args.inputs)
    names = _output_names(inputs)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder (detect writes one file per "
                         "input into the folder --out)")
    calib = read_calib(args.calib) if args.calib else None
    detector = _load_detector(args)
    data_cfg = detector.cfg.data
    dims = (args.point_dims if getattr(args, "point_dims", None) is not None
            else getattr(data_cfg, "point_dims", None))
    inten = (args.intensity_max if getattr(args, "intensity_max", None) is not None
             else getattr(data_cfg, "intensity_max", None))
    if dims is not None and dims < 3 or inten is not None and inten < 0:
        raise UsageError(f"--point-dims must be >= 3 and --intensity-max >= 0, got {dims}, "
                         f"{inten}")
    fmt = args.format
    if fmt == "kitti" and calib is None:
        print("parta2 detect: no --calib given, so KITTI camera-frame labels cannot be written; "
              "writing LiDAR-frame JSON instead")
        fmt = "json"
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for path, stem in zip(inputs, names):
        det = _detect_one(detector, path, stem, calib, dims, inten)
        total += len(det)
        if fmt == "kitti":
            target = out / f"{stem}.txt"
            write_label(target, detections_to_kitti(det, calib, tuple(DEFAULT_IMAGE_SIZE)))
        else:
            target = out / f"{stem}.json"
            target.write_text(json.dumps(detections_to_json(det, str(path)), indent=1))
        print(f"{path}: {len(det)} detections -> {target}", flush=True)
    print(f"{len(inputs)} file(s), {total} detections, written to {out}")
    return 0
