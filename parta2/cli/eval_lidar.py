"""``parta2 eval`` on camera-free label folders (``parta2.eval.lidar``).

``--gt`` holds label files of 8 fields a line (``x y z dx dy dz heading class``, LiDAR
frame), ``--det`` result files of 9 (score last), as ``parta2 evaluate`` writes for the
camera-free layout. Difficulty (``--difficulty``, comma list, default ``range`` plus
``points`` when point files are found): range bands (``--range-bands``) and points in the
GT box (``--point-levels``; the points are counted in ``--points DIR``, default the
``points/`` folder beside ``--gt``); ``none`` switches the filter off. ``--iou Car=0.7,..``
sets overlap thresholds. The JSON names each difficulty definition used.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from parta2.errors import ConfigError, Parta2Error
from parta2.eval.lidar import (
    evaluate_lidar,
    format_lidar_table,
    make_difficulty,
    read_lidar_folders,
)


def _numbers(text: str | None, kind, flag: str):
    if text is None:
        return None
    try:
        return [kind(t) for t in text.split(",") if t.strip()]
    except ValueError as exc:
        raise ConfigError(f"{flag} {text!r}: expected comma-separated numbers") from exc


def _ious(text: str | None) -> dict[str, float]:
    out = {}
    for part in (text or "").split(","):
        if not part.strip():
            continue
        name, eq, value = part.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            eq = ""
        if not eq:
            raise ConfigError(f"--iou {text!r}: expected CLASS=IOU[,CLASS=IOU...]")
    return out


def eval_lidar_from_args(args, classes: list[str], json_path: Path | None) -> int:
    """The camera-free branch of ``parta2 eval`` (``classes`` and ``--json`` already checked)."""
    gt = Path(args.gt)
    points = Path(args.points) if getattr(args, "points", None) else None
    if points is None and (gt.parent / "points").is_dir():
        points = gt.parent / "points"
    names = [d.strip() for d in (args.difficulty or "").split(",") if d.strip()]
    if not names:
        names = ["range", "points"] if points is not None else ["range"]
    bands = _numbers(args.range_bands, float, "--range-bands")
    if bands is not None:
        bands = bands + [float("inf")]
    levels = _numbers(args.point_levels, int, "--point-levels")
    diffs = [make_difficulty(n, bands, levels) for n in names]
    if any(d.name == "points" for d in diffs) and points is None:
        raise ConfigError("--difficulty points counts the points in each GT box: give the "
                          f"point files with --points DIR (no {gt.parent / 'points'})")
    inputs = read_lidar_folders(gt, Path(args.det),
                                Path(args.split) if args.split else None,
                                points_dir=points if any(d.name == "points" for d in diffs)
                                else None,
                                point_dims=getattr(args, "point_dims", None),
                                missing_as_empty=args.missing_as_empty)
    for c in classes:
        if not any((np.char.lower(f.names.astype(str)) == c.lower()).any()
                   for f in inputs.gt_frames):
            print(f"parta2 eval: warning: no {c} in the ground truth of the {len(inputs.ids)} "
                  "evaluated frames: its AP is 0 whatever the detections", file=sys.stderr)
    ious = _ious(getattr(args, "iou", None))
    results = {d.name: evaluate_lidar(inputs.gt_frames, inputs.det_frames, classes, d,
                                      min_overlaps=ious) for d in diffs}
    for d in diffs:
        print(inputs.describe(classes, d) if d is diffs[0] else
              f"difficulty by {d.name}: {d.definition}")
    print("\n\n".join(format_lidar_table(r) for r in results.values()))
    if json_path is not None:
        try:
            json_path.write_text(json.dumps({**inputs.summary(classes), "lidar": results},
                                            indent=2))
        except OSError as exc:
            raise Parta2Error(f"--json {json_path}: cannot write ({exc.strerror})") from exc
    return 0


def label_format(args) -> str:
    """``kitti`` or ``custom`` for ``parta2 eval``: ``--format``, else by the field count of
    the first label line of ``--gt`` (8: camera-free, 15: KITTI)."""
    if args.format != "auto":
        return args.format
    gt = Path(args.gt)
    if gt.is_dir():
        for path in sorted(gt.glob("*.txt"))[:20]:
            for line in path.read_text(errors="replace").splitlines():
                if line.strip() and not line.startswith("#"):
                    return "custom" if len(line.split()) == 8 else "kitti"
    return "kitti"


_CUSTOM_ONLY = ("difficulty", "points", "range_bands", "point_levels", "iou", "point_dims")


def check_kitti_args(args) -> None:
    """Refuse the camera-free options on KITTI label folders (they would be ignored)."""
    from parta2.cli import UsageError

    given = [f"--{k.replace('_', '-')}" for k in _CUSTOM_ONLY if getattr(args, k, None)]
    if given:
        raise UsageError(f"{', '.join(given)}: for camera-free labels (8 fields a line); "
                         f"--gt {args.gt} holds KITTI label files (--format custom to force)")
