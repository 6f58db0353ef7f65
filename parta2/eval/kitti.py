"""The official KITTI object metric: 2D / BEV / 3D AP and AOS, R11 and R40.

Exactly ``shared/specs/kitti-eval.md`` (the devkit's ``evaluate_object.cpp``
[DK], which OpenPCDet's ``eval.py`` [PY] ports): per class and difficulty,
metrics ``bbox`` (2D), ``bev``, ``3d`` and ``aos``; the strict overlap set
(0.7/0.5/0.5) and the relaxed one (BEV/3D 0.5/0.25/0.25); neighbour classes
(Van for Car, Person_sitting for Pedestrian), DontCare (2D only), the height /
occlusion / truncation filters, the two matching passes, the 41-threshold
selection and the precision maximum over threshold index. Overlaps are
float64 (exact polygon clipping from :mod:`parta2.geometry`).

Where the devkit and OpenPCDet differ (spec §6) this module follows:
- GT height test ``<=`` MIN_HEIGHT ([DK], [PY]);
- every requested class is evaluated, AP 0 without detections ([PY]);
- DontCare and class names compared case-insensitively ([DK]);
- AOS is reported (``None`` otherwise) unless some detection has alpha == −10 ([DK]).

Annotations (``gt_annos`` / ``det_annos``): one entry per frame, in the same
frame order, each either a ``list[KittiObject]`` (:mod:`parta2.data.kitti`;
detections need a score) or an OpenPCDet-style dict of arrays ``name (N,)``,
``truncated``, ``occluded``, ``alpha``, ``bbox (N,4)``, ``dimensions (N,3)`` in
OpenPCDet's **l, h, w** order, ``location (N,3)``, ``rotation_y``, ``score``
(detections). GT objects of every type (DontCare included) go in the GT list.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parta2.data.kitti.io import KittiObject, read_label_arrays, read_split
from parta2.errors import ConfigError, DataFormatError, Parta2Error
from parta2.eval.kitti_match import (
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT,
    ap_r11,
    ap_r40,
    max_to_the_right,
    precision_curve,
)
from parta2.eval.kitti_overlap import (
    camera_to_geometry_boxes,
    image_overlap_aligned,
    pair_overlaps_bev_3d,
    same_frame_pairs,
)

__all__ = [
    "CLASS_NAMES",
    "DEFAULT_CLASSES",
    "DIFFICULTIES",
    "KITTI_TYPES",
    "METRICS",
    "MIN_OVERLAPS",
    "FolderInputs",
    "MissingFilesError",
    "evaluate",
    "evaluate_folders",
    "format_table",
    "read_folders",
]

CLASS_NAMES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck")
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")
NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}  # ignored GT of class c (spec §2)

# [PY] get_official_eval_result, per class in CLASS_NAMES order (spec §5).
_STRICT = (0.7, 0.5, 0.5, 0.7, 0.5, 0.7)
MIN_OVERLAPS = {
    "strict": {"bbox": _STRICT, "bev": _STRICT, "3d": _STRICT},
    "relaxed": {
        "bbox": (0.7, 0.5, 0.5, 0.7, 0.5, 0.5),
        "bev": (0.5, 0.25, 0.25, 0.5, 0.25, 0.5),
        "3d": (0.5, 0.25, 0.25, 0.5, 0.25, 0.5),
    },
}
_CODE = {c.lower(): i for i, c in enumerate(CLASS_NAMES)}  # other types: len(CLASS_NAMES)
# Detections below the largest MIN_HEIGHT may be "ignored" (idt = 1) for any class.
_MAX_MIN_HEIGHT = max(MIN_HEIGHT)


class _Annos:
    """All frames' boxes concatenated in frame order, then file order.

    Attributes: ``frame (N,) int64``, ``name (N,)`` lower-case str,
    ``truncated, occluded, alpha, score (N,) float64``, ``bbox (N,4)``,
    ``cam (N,7)`` camera box ``x, y, z, h, w, l, ry``, ``code (N,)`` class index.
    """

    def __init__(self, frame, name, values: np.ndarray):
        self.frame = np.asarray(frame, dtype=np.int64)
        self.name = np.asarray(name, dtype=str)
        v = values.reshape(-1, 15)
        self.truncated, self.occluded, self.alpha = v[:, 0], v[:, 1], v[:, 2]
        self.bbox = v[:, 3:7]
        self.cam = np.concatenate([v[:, 10:13], v[:, 7:10], v[:, 13:14]], axis=1)
        self.score = v[:, 14]
        self.code = _class_codes(self.name)  # (N,) index in CLASS_NAMES, len(...) if other

    def subset(self, keep: np.ndarray) -> _Annos:
        out = _Annos.__new__(_Annos)
        for k in ("frame", "name", "truncated", "occluded", "alpha", "bbox", "cam", "score",
                  "code"):
            setattr(out, k, getattr(self, k)[keep])
        return out

    def __len__(self) -> int:
        return self.frame.size


def _frame_table(frame) -> tuple[list[str], np.ndarray]:
    """One frame's annotations -> (types, (n, 15) values) as ``read_label_arrays``."""
    if isinstance(frame, tuple) and len(frame) == 2 and isinstance(frame[1], np.ndarray):
        return list(frame[0]), np.asarray(frame[1], dtype=np.float64).reshape(-1, 15)
    if isinstance(frame, dict):
        names = [str(n) for n in np.asarray(frame["name"]).reshape(-1)]
        n = len(names)

        def col(key: str, width: int, default: float = float("nan")) -> np.ndarray:
            if key not in frame:
                return np.full((n, width), default)
            return np.asarray(frame[key], dtype=np.float64).reshape(n, width)

        lhw = col("dimensions", 3)
        values = np.concatenate([
            col("truncated", 1, 0.0), col("occluded", 1, 0.0), col("alpha", 1, -10.0),
            col("bbox", 4), lhw[:, [1, 2, 0]], col("location", 3), col("rotation_y", 1),
            col("score", 1)], axis=1)
        return names, values
    objs: Sequence[KittiObject] = frame
    values = np.array([
        [o.truncated, o.occluded, o.alpha, *o.bbox, *o.dimensions, *o.location, o.rotation_y,
         math.nan if o.score is None else o.score] for o in objs], dtype=np.float64)
    return [o.type for o in objs], values.reshape(-1, 15)


def _collect(annos: Sequence) -> _Annos:
    names: list[str] = []
    frames, tables = [], []
    for i, fr in enumerate(annos):
        t, v = _frame_table(fr)
        names.extend(t)
        frames.append(np.full(len(t), i, dtype=np.int64))
        tables.append(v)
    if not tables:
        return _Annos(np.zeros(0, np.int64), np.zeros(0, str), np.zeros((0, 15)))
    lower = np.char.lower(np.asarray(names, dtype=str)) if names else np.zeros(0, str)
    return _Annos(np.concatenate(frames), lower, np.concatenate(tables))


def _class_codes(names: np.ndarray) -> np.ndarray:
    """(N,) lower-case names -> (N,) int64 index in CLASS_NAMES (len(CLASS_NAMES) if other)."""
    uniq, inv = np.unique(names, return_inverse=True)
    table = np.array([_CODE.get(u, len(CLASS_NAMES)) for u in uniq], dtype=np.int64)
    return table[inv.reshape(-1)] if uniq.size else np.zeros(0, np.int64)


def _gt_codes(cls: str) -> list[int]:
    """Codes of the GT types that take part for class ``cls``: itself and its neighbour."""
    c = cls.lower()
    return [_CODE[c]] + ([_CODE[NEIGHBOUR[c]]] if c in NEIGHBOUR else [])


def _canonical_classes(classes: Sequence[str] | str) -> list[str]:
    if isinstance(classes, str):
        classes = [classes]
    by_lower = {c.lower(): c for c in CLASS_NAMES}
    out = []
    for c in classes:
        if c.lower() not in by_lower:
            raise ConfigError(f"unknown KITTI class {c!r}; choose from {', '.join(CLASS_NAMES)}")
        if by_lower[c.lower()] not in out:
            out.append(by_lower[c.lower()])
    return out


def _ignored_gt(gt: _Annos, cls: str, difficulty: int | None) -> np.ndarray:
    """(G,) int8: 0 valid, 1 ignored (neighbour or too hard), -1 other class (spec §2);
    ``difficulty`` None: no box is too hard (the filter off)."""
    codes = _gt_codes(cls)
    is_c = gt.code == codes[0]
    neighbour = np.isin(gt.code, codes[1:])
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    if difficulty is None:
        hard = np.zeros(len(gt), bool)
    else:
        hard = ((gt.occluded > MAX_OCCLUSION[difficulty])
                | (gt.truncated > MAX_TRUNCATION[difficulty]) | (height <= MIN_HEIGHT[difficulty]))
    out = np.full(len(gt), -1, dtype=np.int8)
    out[neighbour | (is_c & hard)] = 1
    out[is_c & ~hard] = 0
    return out


def _ignored_det(det: _Annos, cls: str, difficulty: int | None) -> np.ndarray:
    """(D,) int8: 1 if smaller than MIN_HEIGHT (any class), else 0 for class c, -1 other;
    ``difficulty`` None: no height rule."""
    height = np.abs(det.bbox[:, 1] - det.bbox[:, 3])
    out = np.where(det.code == _CODE[cls.lower()], 0, -1).astype(np.int8)
    if difficulty is not None:
        out[height < MIN_HEIGHT[difficulty]] = 1
    return out


def evaluate(gt_annos: Sequence, det_annos: Sequence, classes: Sequence[str] = DEFAULT_CLASSES,
             *, overlap_sets: Sequence[str] = ("strict", "relaxed"),
             compute_aos: bool | None = None, difficulty_filter: bool = True) -> dict:
    """The KITTI metric of detections against ground truth.

    Args:
        gt_annos: per frame, the GT objects (format in the module docstring).
        det_annos: per frame (same order and length), the detections.
        classes: any of ``CLASS_NAMES`` (case-insensitive).
        overlap_sets: ``"strict"`` (key ``"Car"``) and/or ``"relaxed"``
            (key ``"Car@relaxed"``), see ``MIN_OVERLAPS``.
        compute_aos: ``None``: AOS unless a detection has alpha == −10 ([DK]).
        difficulty_filter: ``False`` switches off the height / occlusion / truncation
            rules (GT and detections): the three levels are then the same, every GT box
            of the class counts (neighbour classes stay ignored). What the camera-free
            metric (``parta2.eval.lidar``, difficulty ``none``) is checked against.

    Returns:
        ``{"Car": {"min_overlap": {"bbox": .7, "bev": .7, "3d": .7},
        "AP_R11": {"bbox": [e, m, h], "bev": [...], "3d": [...], "aos": [...] or None},
        "AP_R40": {...}}, "Car@relaxed": {...}, ...}``; AP in percent (NaN only
        in the pathological case TP+FP = 0 at a threshold, spec §6.7).

    Raises:
        ValueError: frame counts differ, or a detection has no score.
        ConfigError: unknown class or overlap set.
    """
    if len(gt_annos) != len(det_annos):
        raise ValueError(f"evaluate: {len(gt_annos)} GT frames but {len(det_annos)} detection frames")
    classes = _canonical_classes(classes)
    for s in overlap_sets:
        if s not in MIN_OVERLAPS:
            raise ConfigError(f"unknown overlap set {s!r}; choose from strict, relaxed")
    gt_all, det = _collect(gt_annos), _collect(det_annos)
    if np.isnan(det.score).any():
        raise ValueError("evaluate: every detection needs a score")
    if compute_aos is None:
        compute_aos = not bool((det.alpha == -10).any())
    is_dc = gt_all.name == "dontcare"
    dc, gt = gt_all.subset(is_dc), gt_all.subset(~is_dc)

    pg, pd, per_class, overlaps = _pairs_and_overlaps(gt, det, classes)
    delta_alpha = gt.alpha[pg] - det.alpha[pd]
    dc_ratio = _dontcare_ratio(det, dc)

    cache: dict = {}
    result: dict = {}
    for c in classes:
        ci = CLASS_NAMES.index(c)
        idx = per_class[c]
        for s in overlap_sets:
            entry = {"min_overlap": {m: MIN_OVERLAPS[s][m][ci] for m in METRICS},
                     "AP_R11": {}, "AP_R40": {}}
            for m in METRICS:
                thr = MIN_OVERLAPS[s][m][ci]
                key = (c, m, thr)
                if key not in cache:
                    aos = compute_aos and m == "bbox"
                    cache[key] = [
                        _curves(gt, det, pg[idx], pd[idx], overlaps[m][idx],
                                delta_alpha[idx] if aos else None,
                                dc_ratio if m == "bbox" else None, c,
                                d if difficulty_filter else None, thr)
                        for d in range(len(DIFFICULTIES))]
                curves = cache[key]
                entry["AP_R11"][m] = [ap_r11(p) for p, _ in curves]
                entry["AP_R40"][m] = [ap_r40(p) for p, _ in curves]
                if m == "bbox":
                    aos_curves = None if curves[0][1] is None else [a for _, a in curves]
            for kind, fn in (("AP_R11", ap_r11), ("AP_R40", ap_r40)):
                entry[kind]["aos"] = None if aos_curves is None else [fn(a) for a in aos_curves]
            result[c if s == "strict" else f"{c}@{s}"] = entry
    return result


def _pairs_and_overlaps(gt: _Annos, det: _Annos, classes: list[str]):
    """Same-frame pairs that matter for some class, and their overlaps for every metric.

    A pair matters for class c if the GT is c or its neighbour and the detection is
    c or smaller than the largest MIN_HEIGHT (it may be "ignored" and absorb a GT).

    Returns:
        ``(pair_gt (P,), pair_det (P,), {class: indices into the pairs},
        {"bbox" | "bev" | "3d": (P,) float64 overlaps})``.
    """
    det_small = np.abs(det.bbox[:, 1] - det.bbox[:, 3]) < _MAX_MIN_HEIGHT
    gt_rel = np.zeros(len(gt), bool)
    det_rel = det_small.copy()
    for c in classes:
        gt_rel |= np.isin(gt.code, _gt_codes(c))
        det_rel |= det.code == _CODE[c.lower()]
    pg, pd = same_frame_pairs(gt.frame, det.frame, np.flatnonzero(gt_rel), np.flatnonzero(det_rel))
    masks = {c: np.isin(gt.code[pg], _gt_codes(c))
             & ((det.code[pd] == _CODE[c.lower()]) | det_small[pd]) for c in classes}
    useful = np.logical_or.reduce(list(masks.values())) if masks else np.zeros(pg.size, bool)
    pg, pd = pg[useful], pd[useful]
    per_class = {c: np.flatnonzero(m[useful]) for c, m in masks.items()}
    det_boxes, gt_boxes = camera_to_geometry_boxes(det.cam), camera_to_geometry_boxes(gt.cam)
    bev, iou3 = pair_overlaps_bev_3d(det_boxes, gt_boxes, pd, pg)
    overlaps = {"bbox": image_overlap_aligned(det.bbox[pd], gt.bbox[pg], criterion=-1),
                "bev": bev, "3d": iou3}
    return pg, pd, per_class, overlaps


def _dontcare_ratio(det: _Annos, dc: _Annos) -> np.ndarray:
    """(D,) max over the frame's DontCare boxes of inter / area(det) (−inf if none)."""
    out = np.full(len(det), -np.inf)
    if len(dc) and len(det):
        pdc, pdet = same_frame_pairs(dc.frame, det.frame, np.arange(len(dc)), np.arange(len(det)))
        ratio = image_overlap_aligned(det.bbox[pdet], dc.bbox[pdc], criterion=0)
        np.fmax.at(out, pdet, ratio)  # fmax: NaN (0/0) never counts as "inside"
    return out


def _curves(gt, det, pg, pd, ov, delta_alpha, dc_ratio, cls, difficulty, thr):
    """(prec, aos) curves after the max-to-the-right step for one class/difficulty/metric."""
    in_dc = np.zeros(len(det), bool) if dc_ratio is None else dc_ratio > thr
    prec, aos, _ = precision_curve(
        pg, pd, ov, _ignored_gt(gt, cls, difficulty), _ignored_det(det, cls, difficulty),
        det.score, det.frame, in_dc, delta_alpha, thr)
    return max_to_the_right(prec), None if aos is None else max_to_the_right(aos)


class MissingFilesError(Parta2Error, FileNotFoundError):
    """Frames of the evaluated list have no label or result file (the message names them)."""


KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")
"""The object types of KITTI's label files (with ``DontCare``); others draw a warning."""

_SHOW = 5  # file names listed in a message


@dataclass
class FolderInputs:
    """What :func:`read_folders` read: the frames to evaluate and how they were chosen.

    Attributes:
        ids: frame ids in evaluation order.
        frames_from: ``"split FILE"`` or ``"every label file in DIR"``.
        gt_annos, det_annos: per frame, ``(types, (n, 15) values)`` (``evaluate`` input).
        missing: ids whose result file is absent, taken as no detections
            (only with ``missing_as_empty``).
        ignored: result file names (``*.txt``) that are no frame id, not read.
        unknown_names: ``{type: (count, first file)}`` of the GT and detection
            types that are neither a KITTI type nor DontCare.
        missing_as_empty: the rule the folders were read with.
    """

    ids: list[str]
    frames_from: str
    gt_annos: list
    det_annos: list
    missing: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    unknown_names: dict = field(default_factory=dict)
    missing_as_empty: bool = False

    def gt_count(self, cls: str) -> int:
        """Number of GT objects of type ``cls`` (case-insensitive) in the evaluated frames."""
        c = cls.lower()
        return sum(sum(t.lower() == c for t in types) for types, _ in self.gt_annos)

    def describe(self, classes: Sequence[str]) -> str:
        """One line: which frames and classes are evaluated, what was skipped."""
        line = (f"evaluated {len(self.ids)} frames (ids from {self.frames_from}), "
                f"classes {', '.join(_canonical_classes(classes))}")
        if self.missing:
            line += (f"; {len(self.missing)} missing result files counted as no detections "
                     "(--missing-as-empty)")
        if self.ignored:
            line += f"; {len(self.ignored)} result files of frames not in the list ignored"
        return line

    def summary(self, classes: Sequence[str]) -> dict:
        """The same as JSON fields: ``frames, frames_from, classes, missing_as_empty,
        missing_results (ids), ignored_results (count)``."""
        return {"frames": len(self.ids), "frames_from": self.frames_from,
                "classes": _canonical_classes(classes), "missing_as_empty": self.missing_as_empty,
                "missing_results": list(self.missing), "ignored_results": len(self.ignored)}

    def warning_messages(self, classes: Sequence[str]) -> list[str]:
        """Messages about unknown type names and requested classes absent from the GT."""
        out = [f"{n} object(s) of type {name!r} (first in {where}): not a KITTI type "
               f"({', '.join(KITTI_TYPES)}) nor DontCare; they count for no class"
               for name, (n, where) in self.unknown_names.items()]
        for c in _canonical_classes(classes):
            if not self.gt_count(c):
                out.append(f"no {c} in the ground truth of the {len(self.ids)} evaluated frames: "
                           f"its AP is 0 whatever the detections")
        return out


def _names(paths: Sequence[Path], n: int = _SHOW) -> str:
    shown = ", ".join(p.name for p in paths[:n])
    return shown + (f", ... ({len(paths) - n} more)" if len(paths) > n else "")


def _folder(path: Path, what: str, flag: str) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"{what} folder not found: {path} ({flag})")
    if not path.is_dir():
        raise DataFormatError(f"{flag} {path}: is a file, not a folder of {what} files")
    return path


def _frame_ids(gt_dir: Path, split_file: Path | None) -> tuple[list[str], str]:
    """(ids, where they come from) of the split file, else of every label file."""
    if split_file is None:
        ids = sorted(p.stem for p in gt_dir.glob("*.txt"))
        if not ids:
            hint = (f"; did you mean {gt_dir / 'label_2'}?"
                    if any((gt_dir / "label_2").glob("*.txt")) else "")
            raise DataFormatError(f"{gt_dir}: no label files (*.txt){hint}")
        return ids, f"every label file in {gt_dir}"
    split_file = Path(split_file)
    if not split_file.is_file():
        guess = gt_dir.parent.parent / "ImageSets" / f"{split_file.name}.txt"
        hint = (f"; --split takes an ImageSets file, e.g. {guess}" if guess.is_file()
                and split_file.suffix != ".txt" else "")
        if split_file.is_dir():
            raise DataFormatError(f"--split {split_file}: is a folder, not a split file of "
                                  f"frame ids{hint}")
        raise FileNotFoundError(f"split file not found: {split_file}{hint}")
    ids = read_split(split_file)
    if not ids:
        raise DataFormatError(f"{split_file}: the split names no frames")
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise DataFormatError(f"{split_file}: frame id {i} appears more than once "
                                  "(it would be evaluated twice)")
        seen.add(i)
    return ids, f"split {split_file}"


def _check_results(det_dir: Path, ids: list[str], from_split: bool,
                   missing_as_empty: bool) -> tuple[list[str], list[str]]:
    """(missing ids, ignored result file names) of ``det_dir`` for ``ids``; raises on the
    empty folder, names matching no id, and (unless ``missing_as_empty``) missing files."""
    stems = {p.stem for p in det_dir.glob("*.txt") if p.is_file()}
    if not stems:
        sub = det_dir / "data"
        hint = (f"; did you mean {sub} (where parta2 evaluate writes them)?"
                if any(sub.glob("*.txt")) else "")
        raise DataFormatError(f"{det_dir}: no result files (*.txt){hint}")
    wanted = set(ids)
    missing = [i for i in ids if i not in stems]
    ignored = sorted(s + ".txt" for s in stems - wanted)
    if len(missing) == len(ids):
        example = min(stems)
        hint = ""
        numbers = {int(i) for i in ids if i.isdigit()}
        if any(s.isdigit() and int(s) in numbers for s in stems):
            hint = (f"; the ids look unpadded: KITTI names are {len(ids[0])}-digit ids "
                    f"such as {ids[0]}.txt")
        raise DataFormatError(
            f"{det_dir}: no result file name matches a frame id, e.g. result {example}.txt "
            f"but frame id {ids[0]}{hint}")
    if missing and not missing_as_empty:
        files = [det_dir / f"{i}.txt" for i in missing]
        msg = (f"{len(missing)} of {len(ids)} frames have no result file in {det_dir}: "
               f"{_names(files)}")
        if not from_split:
            msg += (f"; the frames are every label file of --gt ({len(ids)}): if the results "
                    "cover a subset (a split), use --split ImageSets/<split>.txt")
        if ignored:
            msg += f"; {len(ignored)} result files match no frame id, e.g. {ignored[0]}"
        msg += ("; a missing result file is an error (as in the KITTI devkit), "
                "--missing-as-empty counts it as a frame without detections")
        raise MissingFilesError(msg)
    return missing, ignored


def _read_gt(label: Path):
    types, values = read_label_arrays(label)
    scored = ~np.isnan(values[:, 14])
    if scored.any():
        row = int(np.flatnonzero(scored)[0])
        lines = [n for n, b in enumerate(label.read_bytes().splitlines(), 1) if b.split()]
        raise DataFormatError(
            f"{label}:{lines[row]}: 16 fields (a score): a result file given as ground truth "
            "(--gt takes label files of 15 fields; are --gt and --det swapped?)")
    return types, values


def _note_unknown(unknown: dict, types: list[str], where: Path) -> None:
    for t in types:
        if t.lower() not in _KNOWN_TYPES:
            n, first = unknown.get(t, (0, where))
            unknown[t] = (n + 1, first)


_KNOWN_TYPES = {t.lower() for t in KITTI_TYPES} | {"dontcare"}


def read_folders(gt_dir: str | Path, det_dir: str | Path, split_file: str | Path | None = None,
                 *, missing_as_empty: bool = False) -> FolderInputs:
    """Read a KITTI label folder and a result folder for :func:`evaluate`.

    The frames are the ids of ``split_file``, else every ``*.txt`` of ``gt_dir``
    (sorted). Every frame needs a label file, and a result file unless
    ``missing_as_empty`` (then a missing one means no detections); result files
    of other frames are ignored (counted in ``FolderInputs.ignored``).

    Raises:
        FileNotFoundError: a folder is missing; :class:`MissingFilesError` (a
            FileNotFoundError) names the frames without a label or result file.
        DataFormatError: a folder that is a file, an empty result folder, result
            names matching no frame id, an empty split or one naming a frame twice,
            a label file with a score column, ``"file:line: reason"`` for a
            malformed line.
    """
    gt_dir = _folder(Path(gt_dir), "ground-truth label", "--gt")
    det_dir = _folder(Path(det_dir), "detection result", "--det")
    if gt_dir.resolve() == det_dir.resolve():
        raise DataFormatError(f"--gt and --det are the same folder: {gt_dir}")
    ids, frames_from = _frame_ids(gt_dir, split_file)
    labels = [gt_dir / f"{i}.txt" for i in ids]
    no_label = [p for p in labels if not p.is_file()]
    if no_label:
        raise MissingFilesError(f"{len(no_label)} of {len(ids)} frames of the {frames_from} "
                                f"have no label file in {gt_dir}: {_names(no_label)}")
    missing, ignored = _check_results(det_dir, ids, split_file is not None, missing_as_empty)
    absent = set(missing)
    gt_annos, det_annos, unknown = [], [], {}
    empty = ([], np.zeros((0, 15)))
    for i, label in zip(ids, labels):
        gt_annos.append(_read_gt(label))
        _note_unknown(unknown, gt_annos[-1][0], label)
        if i in absent:
            det_annos.append(empty)
            continue
        res = det_dir / f"{i}.txt"
        det_annos.append(read_label_arrays(res, with_score=True))
        _note_unknown(unknown, det_annos[-1][0], res)
    return FolderInputs(ids, frames_from, gt_annos, det_annos, missing, ignored, unknown,
                        missing_as_empty)


def evaluate_folders(gt_dir: str | Path, det_dir: str | Path, split_file: str | Path | None = None,
                     classes: Sequence[str] = DEFAULT_CLASSES, *, missing_as_empty: bool = False,
                     **kwargs) -> dict:
    """:func:`evaluate` on a KITTI label folder and a result folder (:func:`read_folders`).

    Args:
        gt_dir: folder of ``NNNNNN.txt`` label files (15 fields per line).
        det_dir: folder of result files (16 fields, score last), one per frame.
        split_file: ``ImageSets`` file of frame ids; default every ``*.txt`` in
            ``gt_dir`` (sorted).
        missing_as_empty: a missing result file means no detections for that
            frame (default: it is an error, as in the KITTI devkit).
        classes, **kwargs: passed to :func:`evaluate`.

    Unknown type names and requested classes without GT are reported with
    :func:`warnings.warn` (once per name).

    Raises:
        as :func:`read_folders`.
    """
    inputs = read_folders(gt_dir, det_dir, split_file, missing_as_empty=missing_as_empty)
    for msg in inputs.warning_messages(classes):
        warnings.warn(msg, stacklevel=2)
    return evaluate(inputs.gt_annos, inputs.det_annos, classes, **kwargs)


def _fmt_row(values, digits: int) -> str:
    return ", ".join(f"{v:.{digits}f}" for v in values)


def format_table(result: dict) -> str:
    """The familiar text table (OpenPCDet ``get_official_eval_result`` layout)::

        Car AP@0.70, 0.70, 0.70:
        bbox AP:90.7769, 89.8973, 89.1261
        bev  AP:...
        3d   AP:...
        aos  AP:90.76, 89.76, 88.97
        Car AP_R40@0.70, 0.70, 0.70:
        ...

    One block per result key (strict set, then relaxed, per class); the aos
    line is left out when AOS was not computed.
    """
    lines = []
    for key, entry in result.items():
        name = key.split("@")[0]
        mo = entry["min_overlap"]
        head = f"{mo['bbox']:.2f}, {mo['bev']:.2f}, {mo['3d']:.2f}"
        for ap_key, label in (("AP_R11", "AP"), ("AP_R40", "AP_R40")):
            ap = entry[ap_key]
            lines.append(f"{name} {label}@{head}:")
            lines.append(f"bbox AP:{_fmt_row(ap['bbox'], 4)}")
            lines.append(f"bev  AP:{_fmt_row(ap['bev'], 4)}")
            lines.append(f"3d   AP:{_fmt_row(ap['3d'], 4)}")
            if ap.get("aos") is not None:
                lines.append(f"aos  AP:{_fmt_row(ap['aos'], 2)}")
    return "\n".join(lines)
