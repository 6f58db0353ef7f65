"""The camera-free dataset layout: files -> :class:`~parta2.structures.Frame`, no calibration.

OpenPCDet's "custom" convention, read directly (no info pickles)::

    ROOT/ImageSets/{train,val,...}.txt   one frame id per line
    ROOT/points/<id>.npy                 (N, C >= 3) real array: x y z [intensity ...]
    ROOT/points/<id>.bin                 or float32 records of data.point_dims values
    ROOT/labels/<id>.txt                 one box per line: x y z dx dy dz heading class

A label line is the LiDAR box of DESIGN.md §2 (``parta2.structures``): (x, y, z) the
geometric centre in metres, dx the length along the heading, dy the width, dz the height,
heading the yaw about +z counter-clockwise from +x in radians, then the class name. A
result file (``parta2 evaluate`` on this layout) adds the score as a 9th field. Blank lines
and lines starting with ``#`` are skipped. :func:`resolve_format` tells the layouts apart
(``data.format``: ``auto`` takes ``custom`` when ROOT has ``points/`` and no ``training/``).

Classes: the target classes are ``data.classes`` (their sizes are the model config's
anchors / mean sizes); label classes listed in ``data.ignore_classes`` are obstacles
(their points stay, nothing is pasted onto them); any other class in a label file is an
error naming the class, the file and the line — a class with no size is never dropped
silently.

The per-box difficulty stored in ``Frame.difficulty`` is the range band of the box centre
(:data:`RANGE_BANDS_M`: 0 below 30 m, 1 below 50 m, 2 beyond, BEV distance from the
sensor), which GT sampling's ``filter_difficulty`` and the recall (bands 0-1) read; the
camera-free metric (``parta2.eval.lidar``) uses range bands and points in the box.

Shape shorthand: N points, M boxes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parta2.data.kitti.io import read_split
from parta2.data.pipeline import range_mask
from parta2.data.pointcloud_io import frame_file_errors, read_bin, read_npy, scale_intensity
from parta2.errors import ConfigError, DataFormatError
from parta2.structures import Frame

__all__ = [
    "RANGE_BANDS_M",
    "POINT_SUFFIXES",
    "LidarLabels",
    "resolve_format",
    "custom_split_ids",
    "point_file",
    "read_custom_points",
    "read_lidar_label",
    "write_lidar_label",
    "format_lidar_line",
    "range_band",
    "count_points_in_boxes",
    "load_custom_frame",
    "missing_custom_files",
]

RANGE_BANDS_M = (0.0, 30.0, 50.0, math.inf)
"""Edges (m) of the range bands: BEV distance ``hypot(x, y)`` of a box centre."""
POINT_SUFFIXES = (".npy", ".bin")
_FIELDS = "x y z dx dy dz heading class"


@dataclass
class LidarLabels:
    """The boxes of one label (or result) file of the camera-free layout.

    Attributes:
        boxes: (M, 7) float64 LiDAR boxes (DESIGN.md §2).
        names: (M,) str class names as written.
        scores: (M,) float64 (result files), or None.
        lines: (M,) int64 1-based line numbers in the file.
        num_points: (M,) int64 points of the frame's cloud inside each box
            (``count_points_in_boxes``), or None when not counted.
    """

    boxes: np.ndarray
    names: np.ndarray
    scores: np.ndarray | None = None
    lines: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    num_points: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.boxes)


def resolve_format(root: str | Path, fmt: str = "auto") -> str:
    """``"kitti"`` or ``"custom"``: ``fmt`` checked against ``root``, or detected (``auto``).

    Raises:
        DataFormatError: ``custom`` asked for but ``root/points`` is no folder.
        ConfigError: an unknown ``fmt``.
    """
    root = Path(root)
    if fmt not in ("auto", "kitti", "custom"):
        raise ConfigError(f"data.format: {fmt!r} is not one of auto, kitti, custom")
    if fmt == "auto":
        return "custom" if (root / "points").is_dir() and not (root / "training").is_dir() \
            else "kitti"
    if fmt == "custom" and not (root / "points").is_dir():
        raise DataFormatError(f"{root}: data.format custom needs a points/ folder "
                              f"(ROOT/points/<id>.npy|.bin, ROOT/labels/<id>.txt)")
    return fmt


def custom_split_ids(root: str | Path, split: str) -> list[str]:
    """The ids of ``ROOT/ImageSets/{split}.txt`` of a camera-free dataset."""
    split_file = Path(root) / "ImageSets" / f"{split}.txt"
    if not split_file.is_file():
        raise DataFormatError(f"{split_file}: split file not found (is {root} a dataset root "
                              "with ImageSets/, points/ and labels/?)")
    return read_split(split_file)


def point_file(root: str | Path, frame_id: str) -> Path:
    """``ROOT/points/<id>.npy`` or ``.bin`` (one of them must exist, not both)."""
    found = [Path(root) / "points" / f"{frame_id}{s}" for s in POINT_SUFFIXES]
    found = [p for p in found if p.is_file()]
    if not found:
        raise FileNotFoundError(2, "no point file (.npy or .bin)",
                                str(Path(root) / "points" / f"{frame_id}.npy"))
    if len(found) > 1:
        raise DataFormatError(f"frame {frame_id}: both {found[0]} and {found[1]} exist; "
                              "keep one point file per frame")
    return found[0]


def read_custom_points(path: str | Path, point_dims: int | None = None,
                       intensity_max: float = 1.0) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` of a ``.npy`` / ``.bin`` point file, the
    intensity scaled by ``intensity_max`` (``parta2.data.pointcloud_io``).

    Rows with a NaN/inf value are an error (the dataset's rule, as for KITTI velodyne).
    """
    path = Path(path)
    if path.suffix.lower() == ".bin":
        pts = read_bin(path, point_dims, allow_nonfinite=False)
    else:
        pts = read_npy(path)
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            raise DataFormatError(f"{path}: {int(bad.sum())} of {len(pts)} points have NaN/inf "
                                  "values")
    return scale_intensity(pts, intensity_max, str(path))


def read_lidar_label(path: str | Path, with_score: bool = False) -> LidarLabels:
    """Parse a camera-free label file (8 fields a line; 9, score last, for results).

    Raises:
        DataFormatError: ``file:line: reason`` — a wrong field count, a value that is no
            finite number, a non-positive size.
        FileNotFoundError: no such file.
    """
    path = Path(path)
    want = 9 if with_score else 8
    rows, names, lines = [], [], []
    for n, raw in enumerate(path.read_bytes().splitlines(), 1):
        text = raw.decode("utf-8", errors="replace").strip()
        if not text or text.startswith("#"):
            continue
        tok = text.split()
        if len(tok) != want:
            what = f"{_FIELDS} score" if with_score else _FIELDS
            extra = ""
            if not with_score and len(tok) == 9:
                extra = " (a 9th field: is this a result file with scores?)"
            elif len(tok) in (15, 16):
                extra = " (a KITTI label_2 line? parta2 convert-labels converts them)"
            raise DataFormatError(f"{path}:{n}: expected {want} fields ({what}), got "
                                  f"{len(tok)}{extra}")
        number_tok = tok[:7] + ([tok[8]] if with_score else [])
        try:
            values = [float(t) for t in number_tok]
        except ValueError:
            bad = next(t for t in number_tok if not _is_float(t))
            raise DataFormatError(f"{path}:{n}: {bad!r} is not a number ({_FIELDS}"
                                  f"{' score' if with_score else ''})") from None
        if not all(math.isfinite(v) for v in values):
            raise DataFormatError(f"{path}:{n}: a NaN/inf value")
        if min(values[3:6]) <= 0:
            raise DataFormatError(f"{path}:{n}: box size dx dy dz = {values[3:6]} must be > 0")
        rows.append(values)
        names.append(tok[7])
        lines.append(n)
    table = np.array(rows, dtype=np.float64).reshape(-1, 8 if with_score else 7)
    return LidarLabels(boxes=table[:, :7], names=np.array(names, dtype="<U64").reshape(-1),
                       scores=table[:, 7] if with_score else None,
                       lines=np.array(lines, dtype=np.int64))


def _is_float(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def format_lidar_line(box: Sequence[float], name: str, score: float | None = None,
                      precision: int = 6) -> str:
    """One label line ``x y z dx dy dz heading class [score]``."""
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"class name {name!r} must be one word")
    nums = " ".join(f"{float(v):.{precision}f}" for v in box)
    return f"{nums} {name}" + ("" if score is None else f" {float(score):.{precision}f}")


def write_lidar_label(path: str | Path, boxes, names: Sequence[str], scores=None,
                      precision: int = 6) -> None:
    """Write (M, 7) LiDAR boxes (numpy or torch) as a camera-free label (or result) file."""
    if hasattr(boxes, "detach"):
        boxes = boxes.detach().cpu().numpy()
    if scores is not None and hasattr(scores, "detach"):
        scores = scores.detach().cpu().numpy()
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    lines = [format_lidar_line(boxes[i], str(names[i]),
                               None if scores is None else float(scores[i]), precision)
             for i in range(len(boxes))]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines))


def range_band(boxes: np.ndarray, edges: Sequence[float] = RANGE_BANDS_M) -> np.ndarray:
    """(M,) int64 index of the band ``[edges[k], edges[k+1])`` of each box centre's BEV
    distance ``hypot(x, y)`` from the sensor (-1 outside every band)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    edges = np.asarray(edges, dtype=np.float64)
    band = np.searchsorted(edges, dist, side="right") - 1
    return np.where((band >= 0) & (band < len(edges) - 1), band, -1).astype(np.int64)


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) int64 points of (N, 3+C) ``points`` inside each of the (M, 7) LiDAR boxes (a
    point inside two boxes counts for both; ``parta2.geometry.points_in_boxes_pairs``)."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    if len(points) == 0 or len(boxes) == 0:
        return np.zeros(len(boxes), np.int64)
    import torch

    from parta2.geometry import points_in_boxes_pairs

    xyz = torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float32))
    _, box_idx = points_in_boxes_pairs(xyz, torch.from_numpy(boxes))
    return np.bincount(box_idx.numpy(), minlength=len(boxes)).astype(np.int64)


def load_custom_frame(
    root: str | Path, frame_id: str, classes: Sequence[str],
    ignore_classes: Sequence[str] = (), point_cloud_range: Sequence[float] | None = None,
    point_dims: int | None = None, intensity_max: float = 1.0, count_points: bool = True,
) -> tuple[Frame, np.ndarray]:
    """Read one frame of the camera-free layout.

    Args:
        root: dataset root (``points/``, ``labels/``, ``ImageSets/``).
        classes: target classes (label k = ``classes[k-1]``).
        ignore_classes: label classes kept as obstacles; any other non-target class
            is an error.
        point_cloud_range: if given, a frame with no point inside it is an error.
        point_dims, intensity_max: how the point file is read (:func:`read_custom_points`).
        count_points: count each labelled box's points (``annos.num_points``, what the
            points-in-box difficulty of the metric reads).
    Returns:
        ``(frame, obstacles)``: the Frame (no calib; ``annos`` the frame's
        :class:`LidarLabels` of target and ignored classes; ``difficulty`` the range
        band; ``num_points_in_gt`` -1) and the (K, 7) float32 boxes of ignored classes.
        Without a ``labels/`` folder (an unlabelled split) there are no boxes and
        ``annos`` is None.
    Raises:
        DataFormatError: naming the frame, the file and the line.
    """
    root = Path(root)
    where = f"frame {frame_id} ({root})"
    with frame_file_errors(where):
        points = read_custom_points(point_file(root, frame_id), point_dims, intensity_max)
        label_path = root / "labels" / f"{frame_id}.txt"
        labels = read_lidar_label(label_path) if label_path.parent.is_dir() else None
    classes, ignore = list(classes), set(ignore_classes)
    if labels is None:
        labels_kept = None
        target = np.zeros(0, bool)
        boxes, names = np.zeros((0, 7)), np.zeros(0, "<U64")
    else:
        known = np.isin(labels.names, classes + sorted(ignore))
        if not known.all():
            k = int(np.flatnonzero(~known)[0])
            raise DataFormatError(
                f"{label_path}:{labels.lines[k]}: class {str(labels.names[k])!r} is not in "
                f"data.classes {classes} (which have anchor / mean sizes in the model config) "
                f"nor in data.ignore_classes {sorted(ignore)}: add it to one of them")
        labels_kept = labels
        boxes, names = labels.boxes, labels.names
        target = np.isin(names, classes)
        if count_points:
            labels_kept.num_points = count_points_in_boxes(points, boxes)
    if point_cloud_range is not None and not range_mask(points, point_cloud_range).any():
        raise DataFormatError(f"{where}: no point inside point_cloud_range "
                              f"{list(point_cloud_range)}")
    gt = boxes[target]
    m = len(gt)
    frame = Frame(
        frame_id=frame_id,
        points=points,
        gt_boxes=gt.astype(np.float32).reshape(m, 7),
        gt_names=names[target].astype("<U32").reshape(m),
        gt_labels=np.array([classes.index(n) + 1 for n in names[target]], np.int64).reshape(m),
        difficulty=range_band(gt),
        occlusion=np.zeros(m, np.int64),
        truncation=np.zeros(m, np.float32),
        num_points_in_gt=np.full(m, -1, np.int64),
        calib=None,
        annos=labels_kept,
    )
    return frame, boxes[~target].astype(np.float32).reshape(-1, 7)


def missing_custom_files(root: str | Path, ids: Sequence[str]) -> list[Path]:
    """The files the frames ``ids`` lack: a point file (``.npy`` or ``.bin``) each, and a
    label file each when ``labels/`` exists."""
    root = Path(root)
    have_labels = (root / "labels").is_dir()
    out = []
    for i in ids:
        if not any((root / "points" / f"{i}{s}").is_file() for s in POINT_SUFFIXES):
            out.append(root / "points" / f"{i}.npy")
        if have_labels and not (root / "labels" / f"{i}.txt").is_file():
            out.append(root / "labels" / f"{i}.txt")
    return out
