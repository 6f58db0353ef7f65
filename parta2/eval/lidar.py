"""The camera-free metric: 3D and BEV AP (R11 and R40) of LiDAR-frame boxes.

The KITTI metric without the camera: the same matching (both greedy passes), the same
41-threshold selection, precision and interpolation, by calling the KITTI metric's own
code (``parta2.eval.kitti_match.precision_curve``, ``ap_r11``, ``ap_r40``,
``max_to_the_right``; overlaps from ``parta2.eval.kitti_overlap.pair_overlaps_bev_3d``,
exact rotated BEV / 3D IoU of the LiDAR boxes, DESIGN.md §2). What changes is what makes
a box *hard*: KITTI's three levels come from the 2D box height, occlusion and
truncation, which a camera-free dataset does not have (OpenPCDet's custom evaluation
fakes every 2D box, so its easy / moderate / hard come out identical). Here a
difficulty definition is one of:

- ``range`` — **range bands**: the BEV distance ``hypot(x, y)`` of a box centre from the
  sensor, disjoint bands ``[0, 30)``, ``[30, 50)``, ``[50, inf)`` m by default (levels
  ``0-30m``, ``30-50m``, ``50m+``). In a band, GT boxes of the class in another band are
  *ignored* (a detection matched to them is neither a TP nor an FP), and so are
  detections whose centre is in another band (never an FP there; a GT of the band whose
  only match is such a detection is not found) — KITTI's rules for the GT boxes and the
  detections that fall outside a level (its too-small 2D boxes).
- ``points`` — **points in the box** (LiDAR returns inside the GT box, counted in the
  frame's cloud): cumulative levels like KITTI's, ``easy`` >= 50 points, ``moderate`` >= 20,
  ``hard`` >= 5 by default; GT boxes with fewer are ignored at that level. Detections are
  never ignored.
- ``none`` — one level ``all``: every GT of the class counts (the agreement check against
  the KITTI metric with its difficulty filter off, ``kitti.evaluate(...,
  difficulty_filter=False)``).

The result names the definition used: ``{"difficulty": {"name", "levels", "definition"},
"<class>": {"min_overlap": {"bev", "3d"}, "AP_R11": {"bev": [per level], "3d": [...]},
"AP_R40": {...}, "num_gt": [per level]}}``. Overlap thresholds default to KITTI's strict
ones for KITTI class names (Car, Van, Truck 0.7; Pedestrian, Person_sitting, Cyclist 0.5)
and :data:`DEFAULT_MIN_OVERLAP` for other classes. Class names are compared
case-insensitively, as in the KITTI metric. KITTI's neighbour classes (Van for Car) are
not applied unless ``neighbours`` says so.

Shape shorthand: G GT boxes and D detections of all frames, P same-frame pairs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parta2.data.custom import (
    RANGE_BANDS_M,
    LidarLabels,
    count_points_in_boxes,
    range_band,
    read_custom_points,
    read_lidar_label,
)
from parta2.data.kitti.io import read_split
from parta2.errors import ConfigError, DataFormatError
from parta2.eval.kitti_match import ap_r11, ap_r40, max_to_the_right, precision_curve
from parta2.eval.kitti_overlap import pair_overlaps_bev_3d, same_frame_pairs

__all__ = [
    "Difficulty",
    "DEFAULT_POINT_LEVELS",
    "DEFAULT_MIN_OVERLAP",
    "LIDAR_METRICS",
    "range_difficulty",
    "points_difficulty",
    "no_difficulty",
    "make_difficulty",
    "evaluate_lidar",
    "read_lidar_folders",
    "format_lidar_table",
]

DEFAULT_POINT_LEVELS = (50, 20, 5)
"""Minimum points in a GT box for easy / moderate / hard."""
DEFAULT_MIN_OVERLAP = 0.5
"""IoU threshold (BEV and 3D) of a class that is not a KITTI class name."""
LIDAR_METRICS = ("bev", "3d")
_KITTI_OVERLAP = {"car": 0.7, "van": 0.7, "truck": 0.7, "pedestrian": 0.5,
                  "person_sitting": 0.5, "cyclist": 0.5}


@dataclass(frozen=True)
class Difficulty:
    """A difficulty definition of the camera-free metric.

    Attributes:
        name: ``"range"``, ``"points"`` or ``"none"``.
        levels: level names, e.g. ``("0-30m", "30-50m", "50m+")``.
        definition: one sentence, written to the JSON.
        edges: ``range``: the band edges in metres (len(levels) + 1).
        min_points: ``points``: minimum points in the GT box per level.
    """

    name: str
    levels: tuple[str, ...]
    definition: str
    edges: tuple[float, ...] = ()
    min_points: tuple[int, ...] = ()

    def describe(self) -> dict:
        return {"name": self.name, "levels": list(self.levels), "definition": self.definition}


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}m+" if math.isinf(hi) else f"{lo:g}-{hi:g}m"


def range_difficulty(edges: Sequence[float] = RANGE_BANDS_M) -> Difficulty:
    """Disjoint range bands ``[edges[k], edges[k+1])`` (metres, BEV distance of the centre)."""
    edges = tuple(float(e) for e in edges)
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])) or edges[0] < 0:
        raise ConfigError(f"range bands must be increasing edges >= 0, got {list(edges)}")
    levels = tuple(_band_name(a, b) for a, b in zip(edges, edges[1:]))
    text = ("range bands of the box centre's BEV distance hypot(x, y) from the sensor, "
            + ", ".join(f"[{a:g}, {b:g})" for a, b in zip(edges, edges[1:]))
            + " m; GT boxes and detections outside a band are ignored in it")
    return Difficulty("range", levels, text, edges=edges)


def points_difficulty(min_points: Sequence[int] = DEFAULT_POINT_LEVELS) -> Difficulty:
    """Cumulative levels by LiDAR points inside the GT box (at least ``min_points[k]``)."""
    mp = tuple(int(m) for m in min_points)
    if not mp or any(m < 0 for m in mp):
        raise ConfigError(f"point levels must be counts >= 0, got {list(mp)}")
    names = ("easy", "moderate", "hard") if len(mp) == 3 else tuple(f">={m}pts" for m in mp)
    text = ("points in the GT box (LiDAR returns inside it): "
            + ", ".join(f"{n} >= {m}" for n, m in zip(names, mp))
            + " points; GT boxes with fewer are ignored at that level, detections never")
    return Difficulty("points", names, text, min_points=mp)


def no_difficulty() -> Difficulty:
    """One level, ``all``: every GT box of the class counts, no detection is ignored."""
    return Difficulty("none", ("all",), "no difficulty filter: every GT box counts")


def make_difficulty(name: str, range_bands: Sequence[float] | None = None,
                    point_levels: Sequence[int] | None = None) -> Difficulty:
    """The definition called ``name`` (``range``, ``points`` or ``none``)."""
    if name == "range":
        return range_difficulty(range_bands if range_bands is not None else RANGE_BANDS_M)
    if name == "points":
        return points_difficulty(point_levels if point_levels is not None
                                 else DEFAULT_POINT_LEVELS)
    if name == "none":
        return no_difficulty()
    raise ConfigError(f"unknown difficulty {name!r}; choose from range, points, none")


class _Boxes:
    """All frames' boxes concatenated in frame order, then file order."""

    def __init__(self, frames: Sequence[LidarLabels], need_points: bool, what: str):
        n = [len(f) for f in frames]
        self.frame = np.repeat(np.arange(len(frames), dtype=np.int64), n)
        self.boxes = (np.concatenate([np.asarray(f.boxes, np.float64).reshape(-1, 7)
                                      for f in frames]) if frames else np.zeros((0, 7)))
        self.name = (np.char.lower(np.concatenate([np.asarray(f.names, str).reshape(-1)
                                                   for f in frames]).astype(str))
                     if frames and sum(n) else np.zeros(0, "<U1"))
        self.score = None
        if what == "det":
            if any(f.scores is None for f in frames if len(f)):
                raise ValueError("evaluate_lidar: every detection needs a score")
            self.score = (np.concatenate([np.asarray(f.scores, np.float64).reshape(-1)
                                          if f.scores is not None else np.zeros(0)
                                          for f in frames]) if frames else np.zeros(0))
        self.num_points = None
        if need_points:
            if any(f.num_points is None for f in frames if len(f)):
                raise ValueError("evaluate_lidar: the points difficulty needs the GT boxes' "
                                 "num_points (count them in the frame's cloud)")
            self.num_points = (np.concatenate([np.asarray(f.num_points, np.int64).reshape(-1)
                                               if f.num_points is not None else np.zeros(0, int)
                                               for f in frames]) if frames else np.zeros(0, int))
        self.band = None

    def __len__(self) -> int:
        return self.frame.size


def _min_overlap(cls: str, min_overlaps: Mapping[str, float] | None) -> float:
    if min_overlaps:
        for k, v in min_overlaps.items():
            if k.lower() == cls.lower():
                return float(v)
    return _KITTI_OVERLAP.get(cls.lower(), DEFAULT_MIN_OVERLAP)


def evaluate_lidar(gt_frames: Sequence[LidarLabels], det_frames: Sequence[LidarLabels],
                   classes: Sequence[str], difficulty: Difficulty | str = "range", *,
                   min_overlaps: Mapping[str, float] | None = None,
                   neighbours: Mapping[str, Sequence[str]] | None = None) -> dict:
    """The camera-free metric (module doc) of detections against ground truth.

    Args:
        gt_frames: per frame, the GT :class:`~parta2.data.custom.LidarLabels` (every class;
            ``num_points`` needed for the ``points`` difficulty).
        det_frames: per frame (same order and length), the detections (with ``scores``).
        classes: the classes to evaluate.
        difficulty: a :class:`Difficulty` or the name of a default one.
        min_overlaps: ``{class: IoU}`` (BEV and 3D), default as in the module doc.
        neighbours: ``{class: [other class, ...]}`` whose GT boxes are ignored for the
            class (KITTI: ``{"Car": ["Van"], "Pedestrian": ["Person_sitting"]}``).
    Returns:
        the result dict of the module doc; AP in percent.
    Raises:
        ValueError: frame counts differ, a detection without a score, the points
            difficulty without GT point counts.
    """
    if len(gt_frames) != len(det_frames):
        raise ValueError(f"evaluate_lidar: {len(gt_frames)} GT frames but {len(det_frames)} "
                         "detection frames")
    diff = make_difficulty(difficulty) if isinstance(difficulty, str) else difficulty
    gt = _Boxes(gt_frames, diff.name == "points", "gt")
    det = _Boxes(det_frames, False, "det")
    if diff.name == "range":
        gt.band, det.band = range_band(gt.boxes, diff.edges), range_band(det.boxes, diff.edges)
    result: dict = {"difficulty": diff.describe()}
    for cls in classes:
        c = cls.lower()
        others = [n.lower() for n in (neighbours or {}).get(cls, ())]
        is_c, is_nb = gt.name == c, np.isin(gt.name, others)
        det_c = det.name == c
        pg, pd = same_frame_pairs(gt.frame, det.frame, np.flatnonzero(is_c | is_nb),
                                  np.flatnonzero(det_c))
        bev, iou3 = pair_overlaps_bev_3d(det.boxes, gt.boxes, pd, pg)
        thr = _min_overlap(cls, min_overlaps)
        entry = {"min_overlap": {"bev": thr, "3d": thr}, "AP_R11": {}, "AP_R40": {},
                 "num_gt": []}
        curves = {m: [] for m in LIDAR_METRICS}
        for level in range(len(diff.levels)):
            ig_gt, ig_det = _ignored(gt, det, is_c, is_nb, det_c, diff, level)
            entry["num_gt"].append(int((ig_gt == 0).sum()))
            for m, ov in (("bev", bev), ("3d", iou3)):
                prec, _, _ = precision_curve(pg, pd, ov, ig_gt, ig_det, det.score, det.frame,
                                             np.zeros(len(det), bool), None, thr)
                curves[m].append(max_to_the_right(prec))
        for kind, fn in (("AP_R11", ap_r11), ("AP_R40", ap_r40)):
            entry[kind] = {m: [fn(p) for p in curves[m]] for m in LIDAR_METRICS}
        result[cls] = entry
    return result


def _ignored(gt: _Boxes, det: _Boxes, is_c, is_nb, det_c, diff: Difficulty, level: int):
    """(G,) and (D,) int8 -1/0/1 (``kitti_match.precision_curve``) for one level."""
    hard = np.zeros(len(gt), bool)
    det_out = np.zeros(len(det), bool)
    if diff.name == "range":
        hard = gt.band != level
        det_out = det.band != level
    elif diff.name == "points":
        hard = gt.num_points < diff.min_points[level]
    ig_gt = np.full(len(gt), -1, np.int8)
    ig_gt[is_nb | (is_c & hard)] = 1
    ig_gt[is_c & ~hard] = 0
    ig_det = np.where(det_c, 0, -1).astype(np.int8)
    ig_det[det_c & det_out] = 1
    return ig_gt, ig_det


# --------------------------------------------------------------------------- folders


@dataclass
class LidarFolderInputs:
    """What :func:`read_lidar_folders` read: ids, where they came from, the labels."""

    ids: list[str]
    frames_from: str
    gt_frames: list[LidarLabels]
    det_frames: list[LidarLabels]
    missing: list[str]

    def describe(self, classes: Sequence[str], difficulty: Difficulty) -> str:
        line = (f"evaluated {len(self.ids)} frames (ids from {self.frames_from}), classes "
                f"{', '.join(classes)}, camera-free metric, difficulty by {difficulty.name}: "
                f"{difficulty.definition}")
        if self.missing:
            line += (f"; {len(self.missing)} missing result files counted as no detections "
                     "(--missing-as-empty)")
        return line

    def summary(self, classes: Sequence[str]) -> dict:
        return {"frames": len(self.ids), "frames_from": self.frames_from,
                "classes": list(classes), "metric": "lidar",
                "missing_results": list(self.missing)}


def read_lidar_folders(gt_dir: str | Path, det_dir: str | Path,
                       split_file: str | Path | None = None, *,
                       points_dir: str | Path | None = None, point_dims: int | None = None,
                       missing_as_empty: bool = False) -> LidarFolderInputs:
    """Read a camera-free label folder (8 fields a line) and a result folder (9, score last).

    The frames are the ids of ``split_file``, else every ``*.txt`` of ``gt_dir``. With
    ``points_dir`` each GT box's points are counted in ``points_dir/<id>.npy|.bin`` (for
    the ``points`` difficulty).

    Raises:
        FileNotFoundError: a folder or a frame's file is missing (results: unless
            ``missing_as_empty``).
        DataFormatError: ``file:line: reason`` for a malformed line; an empty folder.
    """
    gt_dir, det_dir = Path(gt_dir), Path(det_dir)
    for d, flag in ((gt_dir, "--gt"), (det_dir, "--det")):
        if not d.is_dir():
            if d.exists():
                raise DataFormatError(f"{flag} {d}: is a file, not a folder")
            raise FileNotFoundError(2, f"folder not found ({flag})", str(d))
    if gt_dir.resolve() == det_dir.resolve():
        raise DataFormatError(f"--gt and --det are the same folder: {gt_dir}")
    if split_file is not None:
        split_file = Path(split_file)
        if not split_file.is_file():
            raise FileNotFoundError(2, "split file not found", str(split_file))
        ids = read_split(split_file)
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise DataFormatError(f"{split_file}: frame id {twice[0]} appears more than once "
                                  "(it would be evaluated twice)")
        frames_from = f"split {split_file}"
    else:
        ids = sorted(p.stem for p in gt_dir.glob("*.txt"))
        frames_from = f"every label file in {gt_dir}"
    if not ids:
        raise DataFormatError(f"{gt_dir}: no label files (*.txt) to evaluate"
                              if split_file is None else f"{split_file}: the split names no frames")
    no_label = [gt_dir / f"{i}.txt" for i in ids if not (gt_dir / f"{i}.txt").is_file()]
    if no_label:
        raise FileNotFoundError(2, f"{len(no_label)} of {len(ids)} frames have no label file, "
                                   "e.g.", str(no_label[0]))
    if not any(det_dir.glob("*.txt")):
        raise DataFormatError(f"{det_dir}: no result files (*.txt)")
    missing = [i for i in ids if not (det_dir / f"{i}.txt").is_file()]
    if missing and not missing_as_empty:
        raise FileNotFoundError(2, f"{len(missing)} of {len(ids)} frames have no result file "
                                   "(--missing-as-empty counts them as no detections), e.g.",
                                str(det_dir / f"{missing[0]}.txt"))
    gt_frames, det_frames = [], []
    for i in ids:
        labels = read_lidar_label(gt_dir / f"{i}.txt")
        if points_dir is not None:
            pts = read_custom_points(_point_file_in(Path(points_dir), i), point_dims,
                                     intensity_max=0)
            labels.num_points = count_points_in_boxes(pts, labels.boxes)
        gt_frames.append(labels)
        det_frames.append(read_lidar_label(det_dir / f"{i}.txt", with_score=True)
                          if i not in missing else
                          LidarLabels(np.zeros((0, 7)), np.zeros(0, str), np.zeros(0)))
    return LidarFolderInputs(ids, frames_from, gt_frames, det_frames, missing)


def _point_file_in(folder: Path, frame_id: str) -> Path:
    for s in (".npy", ".bin"):
        if (folder / f"{frame_id}{s}").is_file():
            return folder / f"{frame_id}{s}"
    raise FileNotFoundError(2, "no point file (.npy or .bin)", str(folder / f"{frame_id}.npy"))


def format_lidar_table(result: dict) -> str:
    """A text table in the KITTI table's layout, one block per class and AP kind::

        difficulty: range (0-30m, 30-50m, 50m+)
        Car AP@0.70 (BEV, 3D) by range: 0-30m, 30-50m, 50m+
        bev  AP:90.9091, 81.8182, 0.0000
        3d   AP:...
        Car AP_R40@0.70 ...
    """
    diff = result["difficulty"]
    lines = [f"difficulty: {diff['name']} ({', '.join(diff['levels'])})"]
    for cls, entry in result.items():
        if cls == "difficulty":
            continue
        thr = entry["min_overlap"]["3d"]
        for ap_key, label in (("AP_R11", "AP"), ("AP_R40", "AP_R40")):
            lines.append(f"{cls} {label}@{thr:.2f} by {diff['name']}: {', '.join(diff['levels'])}"
                         f" (GT boxes {', '.join(map(str, entry['num_gt']))})")
            for m, pad in (("bev", " "), ("3d", "  ")):
                lines.append(f"{m}{pad}AP:" + ", ".join(f"{v:.4f}" for v in entry[ap_key][m]))
    return "\n".join(lines)
