"""The ``parta2`` command: parses arguments and calls the library.

The command layer: the only code in parta2 that sees an ``argparse.Namespace``.
Each subcommand is a small function that imports what it needs lazily (so
``parta2 --help`` is instant) and calls library functions with plain
arguments; the longer ones live in a module of this package each
(``cli.train``, ``cli.evaluate``, ``cli.detect``, ``cli.viz``, ``cli.ablate``).
User-facing errors print one line, ``parta2 CMD: error: MESSAGE``, and no
traceback: :class:`~parta2.errors.Parta2Error` (exit 1; :class:`UsageError`,
arguments that contradict each other or name the wrong kind of thing, exit 2
like argparse's own errors) and any ``OSError`` (a missing, unreadable or
unwritable path: the message names it; exit 1). A subcommand that is not built
yet says so and exits 2. Anything else is a bug and keeps its traceback.
``parta2 --debug CMD ...`` (or ``PARTA2_DEBUG=1``) prints the traceback of a
user error too. Open progress bars are closed before the line is printed, so
that it does not end up glued onto a bar.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

from parta2.errors import Parta2Error
from parta2.machine import apply_malloc_policy, apply_openmp_policy
from parta2.version import __version__

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_NOT_BUILT = 2


class NotBuiltError(Exception):
    """A subcommand whose implementation has not landed yet."""


class UsageError(Parta2Error):
    """Command-line arguments that contradict each other or name the wrong kind of thing
    (``--out`` an existing file, ...): printed like :class:`Parta2Error`, exit 2."""


def _need(module: str, name: str):
    """Import ``module.name`` or raise NotBuiltError if that part is not built."""
    import importlib

    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or module.startswith(exc.name + ".")):
            raise NotBuiltError(f"{module} is not built yet") from exc
        raise
    try:
        return getattr(mod, name)
    except AttributeError as exc:
        raise NotBuiltError(f"{module}.{name} is not built yet") from exc


def _floats(text: str | None, count: int, flag: str) -> tuple[float, ...] | None:
    """``"a,b,c"`` as ``count`` floats (None stays None); a ConfigError naming ``flag``."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        from parta2.errors import ConfigError

        raise ConfigError(f"{flag} needs {count} comma-separated numbers, got {text!r}")
    return values


def _classes(text: str | None) -> list[str] | None:
    return None if text is None else [c.strip() for c in text.split(",") if c.strip()]


# --------------------------------------------------------------------------- commands


def cmd_synth(args) -> int:
    generate_dataset = _need("parta2.data.synthetic", "generate_dataset")
    generate_dataset(
        out=Path(args.out),
        frames=args.frames,
        seed=args.seed,
        val_fraction=args.val_fraction,
        beams=args.beams,
        images=args.images,
        progress=not args.quiet,
        layout=args.format,
        point_dims=args.point_dims,
        intensity_max=args.intensity_max,
        label_range=_floats(args.label_range, 4, "--label-range"),
    )
    print(f"wrote {args.frames} frames to {args.out}")
    return 0


def _output_file(text: str, flag: str) -> Path:
    """``Path(text)`` after checking it can be written as a file (its parent is created)."""
    path = Path(text)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder; give a file path such as "
                          f"{path / 'metrics.json'}")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {path}: {parent} is a file, not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Parta2Error(f"{flag} {path}: cannot create its folder ({exc.strerror})") from exc
    return path


def cmd_eval(args) -> int:
    read_folders = _need("parta2.eval.kitti", "read_folders")
    evaluate = _need("parta2.eval.kitti", "evaluate")
    format_table = _need("parta2.eval.kitti", "format_table")
    classes = _classes(args.classes) or ["Car", "Pedestrian", "Cyclist"]
    json_path = _output_file(args.json, "--json") if args.json else None
    if _need("parta2.cli.eval_lidar", "label_format")(args) == "custom":
        return _need("parta2.cli.eval_lidar", "eval_lidar_from_args")(args, classes, json_path)
    _need("parta2.cli.eval_lidar", "check_kitti_args")(args)
    inputs = read_folders(Path(args.gt), Path(args.det),
                          split_file=Path(args.split) if args.split else None,
                          missing_as_empty=args.missing_as_empty)
    for msg in inputs.warning_messages(classes):  # (raises on an unknown class)
        print(f"parta2 eval: warning: {msg}", file=sys.stderr)
    result = evaluate(inputs.gt_annos, inputs.det_annos, classes)
    print(inputs.describe(classes))
    print(format_table(result))
    if json_path is not None:
        try:
            json_path.write_text(json.dumps({**inputs.summary(classes), **result}, indent=2))
        except OSError as exc:
            raise Parta2Error(f"--json {json_path}: cannot write ({exc.strerror})") from exc
    return 0


def _command(module: str, name: str):
    """A subcommand that lives in its own module: ``module.name(args)``, imported on use."""
    def run(args) -> int:
        return _need(module, name)(args)
    return run


def cmd_convert(args) -> int:
    from parta2.engine.openpcdet import convert_openpcdet, export_openpcdet

    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the file to write")
    if args.target == "openpcdet":
        if args.config or args.overrides:
            raise UsageError("--to openpcdet takes the parta2 checkpoint as it is "
                             "(no --config / --set)")
        info = export_openpcdet(args.checkpoint, out)
        print(f"wrote {out} (OpenPCDet checkpoint; {info['version']})")
        return 0
    info = convert_openpcdet(args.checkpoint, out, args.config, args.overrides)
    what = info.get("preset") or (args.config and Path(args.config).name)
    extra = ", ".join(f"{k} {info[k]}" for k in ("epoch", "version") if k in info)
    print(f"wrote {out} (OpenPCDet {what}{'; ' + extra if extra else ''})")
    return 0


def cmd_export(args) -> int:
    import time

    from parta2.engine.build import model_from_checkpoint
    from parta2.export.exporter import export_detector

    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the file to write")
    want = ".onnx" if args.format == "onnx" else ".pt2"
    if out.suffix != want:
        raise UsageError(f"--format {args.format} writes a {want} file; --out {out} ends "
                         f"{out.suffix or 'without a suffix'}")
    if args.format == "onnx":
        import importlib.util

        missing = [m for m in ("onnx", "onnxscript") if importlib.util.find_spec(m) is None]
        if missing:
            raise UsageError(f"--format onnx needs {' and '.join(missing)}: "
                             "pip install 'parta2[deploy]'")
    model, cfg = model_from_checkpoint(args.checkpoint, "cpu")
    start = time.perf_counter()
    print(f"exporting {args.checkpoint} as {args.format} (traces the whole detector; "
          "about a minute)...", flush=True)
    export_detector(model, cfg, args.format, out)
    size = out.stat().st_size / 2**20
    print(f"wrote {out} ({size:.1f} MB, {time.perf_counter() - start:.0f} s): points (N, 4) -> "
          f"boxes (K, 7), scores (K,), labels (K,); classes {cfg.class_names}")
    return 0


def cmd_demo(args) -> int:
    demo_main = _need("parta2.engine.demo", "run_demo")
    return demo_main(Path(args.out), fast=args.fast, epochs=args.epochs, procs=args.procs,
                     sparse_gemm=args.sparse_gemm)


# --------------------------------------------------------------------------- parser


#: parta2.sparse.backend.GEMM_PRECISIONS, spelt out so that building the parser imports no
#: torch (tests/engine/test_detect.py checks that the two agree)
SPARSE_GEMM_CHOICES = ("float32", "bfloat16", "auto")


def _sparse_gemm_flag(s) -> None:
    s.add_argument("--sparse-gemm", choices=SPARSE_GEMM_CHOICES, default=None,
                   help="GEMM precision of the sparse convolutions (default: the checkpoint "
                        "config's model.sparse_gemm); auto: bfloat16 on a CPU with native "
                        "bf16 dot products (AVX512-BF16, AMX), else float32 (docs/sparse.md)")


def _point_flags(s, dims_default: str = "data.point_dims of --config, else 4",
                 inten_default: str = "data.intensity_max of --config, else 1") -> None:
    """``--point-dims`` and ``--intensity-max`` (how point files are read)."""
    s.add_argument("--point-dims", type=int, default=None,
                   help=f"float32 values per point of .bin files (default {dims_default}; "
                        "nuScenes .pcd.bin: 5)")
    s.add_argument("--intensity-max", type=float, default=None,
                   help=f"the sensor's full-scale intensity, divided out (default "
                        f"{inten_default}; most sensors 255; 0: no intensity)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="parta2",
        description="Part-A2 net LiDAR 3D object detection (KITTI format), CPU and CUDA.",
    )
    p.add_argument("--version", action="version", version=f"parta2 {__version__}")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error too (also PARTA2_DEBUG=1)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("synth", help="simulate a 64-beam LiDAR world as a KITTI-format dataset")
    s.add_argument("--out", required=True, help="dataset root to write")
    s.add_argument("--frames", type=int, required=True, help="number of frames")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--val-fraction", type=float, default=0.5, help="fraction of frames in val")
    s.add_argument("--beams", type=int, default=64, help="LiDAR beams (64 = HDL-64E)")
    s.add_argument("--images", action="store_true", help="also write image_2 PNG renderings")
    s.add_argument("--format", choices=["kitti", "custom"], default="kitti",
                   help="custom: the camera-free layout (points/, labels/, ImageSets/)")
    s.add_argument("--point-dims", type=int, default=None,
                   help="custom: write .bin files of this many float32 per point")
    s.add_argument("--intensity-max", type=float, default=1.0,
                   help="custom: intensities written on a 0-N scale (e.g. 255)")
    s.add_argument("--label-range", default=None, metavar="XMIN,YMIN,XMAX,YMAX",
                   help="label only targets centred in this LiDAR BEV rectangle (m; e.g. a "
                        "detector's point cloud range), the others as DontCare")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("prepare", help="build the ground-truth sampling database of a dataset")
    s.add_argument("--data", required=True, help="dataset root (KITTI or camera-free layout)")
    s.add_argument("--split", default="train")
    s.add_argument("--classes", default=None, help="comma-separated (default Car,Pedestrian,Cyclist)")
    s.add_argument("--config", default=None, help="run config whose data section to use")
    _point_flags(s)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_command("parta2.cli.prepare", "prepare_from_args"))

    s = sub.add_parser("train", help="train a Part-A2 model")
    s.add_argument("--config", required=True, help="YAML config (see configs/)")
    s.add_argument("--data", required=True, help="KITTI-layout dataset root")
    s.add_argument("--out", required=True, help="run folder")
    s.add_argument("--epochs", type=int, default=None)
    s.add_argument("--batch-size", type=int, default=None)
    s.add_argument("--resume", action="store_true", help="continue from RUN/checkpoints/last.pt")
    s.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if available)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.lr=0.003 (repeatable)")
    _point_flags(s, "the config's data.point_dims", "the config's data.intensity_max")
    s.set_defaults(func=_command("parta2.cli.train", "train_from_args"))

    s = sub.add_parser("evaluate", help="run a checkpoint on a split: KITTI results + metrics.json")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="val")
    s.add_argument("--out", required=True)
    s.add_argument("--device", default=None)
    _sparse_gemm_flag(s)
    _point_flags(s, "the checkpoint's data.point_dims", "the checkpoint's data.intensity_max")
    s.set_defaults(func=_command("parta2.cli.evaluate", "evaluate_from_args"))

    s = sub.add_parser("eval", help="the KITTI (or camera-free) metric on label/result folders")
    s.add_argument("--gt", required=True, help="folder of KITTI label files")
    s.add_argument("--det", required=True, help="folder of KITTI result files (16 fields)")
    s.add_argument("--split", default=None, help="ImageSets file of frame ids (default: every label)")
    s.add_argument("--classes", default=None, help="comma-separated (default Car,Pedestrian,Cyclist)")
    s.add_argument("--json", default=None, help="write the results as JSON here")
    s.add_argument("--missing-as-empty", action="store_true",
                   help="a frame without a result file has no detections (default: an error, "
                        "as in the KITTI devkit)")
    s.add_argument("--format", choices=["auto", "kitti", "custom"], default="auto",
                   help="custom: camera-free LiDAR-frame labels (8 fields; results 9); "
                        "auto: by the first label line's field count")
    s.add_argument("--difficulty", default=None,
                   help="custom: range, points, none (comma list; default range[,points])")
    s.add_argument("--points", default=None, help="custom: point files, for --difficulty points "
                   "(default: points/ beside --gt)")
    s.add_argument("--range-bands", default=None, metavar="E,E,...",
                   help="custom: range band edges in m (default 0,30,50; the last band is open)")
    s.add_argument("--point-levels", default=None, metavar="N,N,N",
                   help="custom: min points in a GT box for easy,moderate,hard (default 50,20,5)")
    s.add_argument("--iou", default=None, metavar="CLASS=IOU,...",
                   help="custom: overlap thresholds (default KITTI's; 0.5 for other classes)")
    s.add_argument("--point-dims", type=int, default=None,
                   help="custom: float32 values per point of .bin point files (default 4)")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("detect", help="run a checkpoint on .bin/.npy/.pcd/.las files")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("inputs", nargs="+", metavar="INPUT")
    s.add_argument("--out", required=True)
    s.add_argument("--calib", default=None, help="KITTI calib file (for camera-frame labels)")
    s.add_argument("--format", choices=["kitti", "json"], default="kitti")
    s.add_argument("--device", default=None)
    s.add_argument("--backend", choices=["torch", "onnxruntime", "openvino"], default=None,
                   help="run an exported file (parta2 export): .onnx on onnxruntime (default) "
                        "or openvino, .pt2 on torch; a .pt checkpoint runs on torch")
    s.add_argument("--threads", type=int, default=None,
                   help="intra-op threads of the --backend runtime (default: its own)")
    _sparse_gemm_flag(s)
    _point_flags(s, "the checkpoint's data.point_dims", "the checkpoint's data.intensity_max")
    s.set_defaults(func=_command("parta2.cli.detect", "detect_from_args"))

    s = sub.add_parser("viz", help="BEV pictures and an interactive 3D HTML page")
    s.add_argument("--checkpoint", default=None)
    s.add_argument("--det", default=None, help="KITTI result folder instead of a checkpoint")
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="val")
    s.add_argument("--frames", default=None, help="comma-separated frame ids (default: first 4)")
    s.add_argument("--out", required=True)
    s.add_argument("--html", action="store_true", help="also write interactive HTML pages")
    s.add_argument("--score-threshold", type=float, default=0.0,
                   help="draw only the detections scoring at least this (default 0: all)")
    _point_flags(s, "the checkpoint's data.point_dims", "the checkpoint's data.intensity_max")
    s.set_defaults(func=_command("parta2.cli.viz", "viz_from_args"))

    s = sub.add_parser("ablate", help="train the paper's ablation settings with equal budgets")
    s.add_argument("--data", required=True, help="KITTI-layout dataset root (e.g. from parta2 synth)")
    s.add_argument("--out", required=True, help="folder for the runs and the Markdown table")
    s.add_argument("--budget", type=int, default=600, help="training iterations per setting")
    s.add_argument("--config", default=None, help="base config (default: the small synthetic one)")
    s.add_argument("--settings", default=None, help="comma-separated subset of setting names")
    s.add_argument("--seeds", default=None, metavar="K,K,...",
                   help="train every setting once per train.seed (e.g. 0,1): mean of paired "
                        "differences, runs/<setting>_seed<k> for the extra seeds")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.set_defaults(func=_command("parta2.cli.ablate", "ablate_from_args"))

    s = sub.add_parser("convert-labels", help="KITTI label_2 (+calib) <-> camera-free labels")
    s.add_argument("--to", required=True, choices=["custom", "kitti"],
                   help="custom: KITTI -> LiDAR-frame labels; kitti: the other way")
    s.add_argument("--labels", required=True, help="folder of the label files to convert")
    s.add_argument("--calib", required=True, help="folder of KITTI calib files (one per frame)")
    s.add_argument("--out", required=True, help="folder to write the converted files into")
    s.add_argument("--split", default=None, help="ImageSets file: convert only these ids")
    s.set_defaults(func=_command("parta2.cli.convert_labels", "convert_labels_from_args"))

    s = sub.add_parser("convert", help="an OpenPCDet Part-A2 checkpoint to parta2, or back")
    s.add_argument("checkpoint", help="OpenPCDet .pth (PartA2.yaml or PartA2_free.yaml model); "
                                      "with --to openpcdet a parta2 checkpoint")
    way = s.add_mutually_exclusive_group()
    way.add_argument("--from", dest="source", choices=["openpcdet"], default="openpcdet",
                     help="the checkpoint's toolkit (openpcdet): write a parta2 checkpoint")
    way.add_argument("--to", dest="target", choices=["openpcdet"], default=None,
                     help="write an OpenPCDet checkpoint of a parta2 one (an OpenPCDet preset's "
                          "architecture)")
    s.add_argument("--config", default=None,
                   help="parta2 config of the same architecture (default: the preset the "
                        "checkpoint's keys name, configs/openpcdet_parta2*_kitti.yaml)")
    s.add_argument("--out", required=True, help="parta2 weights checkpoint to write")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override (repeatable), e.g. model.roi_head.score_threshold=0.3")
    s.set_defaults(func=cmd_convert)

    s = sub.add_parser("export", help="the whole detector as one ONNX or torch.export file")
    s.add_argument("--checkpoint", required=True, help="parta2 checkpoint to export")
    s.add_argument("--format", choices=["onnx", "torch-export"], required=True,
                   help="onnx (.onnx: ONNX Runtime, OpenVINO) or torch-export (.pt2)")
    s.add_argument("--out", required=True, help="file to write (.onnx or .pt2)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("demo", help="synthesise data, train a small model, evaluate, draw")
    s.add_argument("--out", default="demo_out")
    s.add_argument("--fast", action="store_true", help="a much smaller run (smoke test)")
    s.add_argument("--epochs", type=int, default=None,
                   help="training epochs over the 240 frames (default the demo config's 3; "
                        "more epochs give more AP in more time: docs/synthetic-data.md)")
    s.add_argument("--procs", type=int, default=None,
                   help="training processes, each with a share of the cores (default: 2 on a "
                        "CPU with 2 or more cores, 1 with CUDA); each step sees one frame "
                        "per process")
    s.add_argument("--sparse-gemm", choices=SPARSE_GEMM_CHOICES, default=None,
                   help="GEMM precision of the sparse convolutions (default auto: bfloat16 "
                        "where the CPU has native bf16; float32 won two of three paired runs "
                        "and took 1.5x the training time: docs/synthetic-data.md)")
    s.set_defaults(func=cmd_demo)
    for s in sub.choices.values():  # also after the command: parta2 detect ... --debug
        s.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help=argparse.SUPPRESS)
    return p


def user_error_message(exc: BaseException) -> str | None:
    """The one-line message of a user's error, or None for a bug (keeps its traceback).

    :class:`Parta2Error`: its message. ``OSError`` (a path that is missing, a folder where
    a file is expected, not writable, ...): ``"<reason>: <path>"`` when it names the path.
    """
    if isinstance(exc, Parta2Error):
        return str(exc) or type(exc).__name__
    if isinstance(exc, OSError):
        if isinstance(exc, NotADirectoryError) and isinstance(exc.filename, (str, bytes)):
            blocker = next((q for q in Path(os.fsdecode(exc.filename)).parents
                            if q.exists() and not q.is_dir()), None)
            if blocker is not None:  # "--out results.txt/sub": name the file in the way
                return f"{blocker} is a file, not a folder (needed for {exc.filename})"
        if exc.filename is not None:
            reason = exc.strerror or type(exc).__name__
            where = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 else "")
            return f"{reason}: {where}"
        return str(exc) or type(exc).__name__
    return None


def _close_progress_bars() -> None:
    """Close live tqdm bars (an error line printed after one would be glued onto it)."""
    tqdm_mod = sys.modules.get("tqdm")
    bars = getattr(getattr(tqdm_mod, "tqdm", None), "_instances", None)
    for bar in list(bars or ()):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 - best effort: never hide the error being reported
            pass
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    apply_openmp_policy()  # before any command imports torch (parta2.machine says why)
    apply_malloc_policy()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_ERROR
    debug = bool(getattr(args, "debug", False)) or os.environ.get("PARTA2_DEBUG", "") not in (
        "", "0")
    try:
        return int(args.func(args) or 0)
    except NotBuiltError as exc:
        _close_progress_bars()
        print(f"parta2 {args.command}: not built yet ({exc})", file=sys.stderr)
        return EXIT_NOT_BUILT
    except KeyboardInterrupt:
        _close_progress_bars()
        print(f"parta2 {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        message = user_error_message(exc)
        _close_progress_bars()
        if message is None:
            raise  # a bug in parta2: the traceback is what a report needs
        if debug:
            traceback.print_exc()
        print(f"parta2 {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE if isinstance(exc, UsageError) else EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
