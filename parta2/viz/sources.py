"""What ``parta2 viz`` draws: frames of a KITTI-layout dataset and their detections.

A :class:`VizFrame` holds one frame ready to draw, in the LiDAR frame:

- the points: with a detector, the stage-I points the model saw (voxel
  centres, after its FOV and range crops) with their predicted part
  locations and foreground scores; otherwise the velodyne points inside the
  camera FOV and the input range (default DESIGN.md §4), the points inside
  a GT box carrying their *ground-truth* part location (so a ``--det`` or
  GT-only picture still shows the part colouring, labelled as GT);
- the labelled boxes (every class but DontCare), converted from the camera
  frame once (``parta2.geometry.boxes_camera_to_lidar``);
- the predicted boxes: from a detect function the caller builds (the command
  passes ``Detector.detect`` of a checkpoint; viz never runs the engine itself)
  or read from KITTI result files (a frame without a result file has none).

Shape shorthand: N points, M GT boxes, K detections, R proposals.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from parta2.errors import ConfigError, DataFormatError
from parta2.structures import Detections

__all__ = ["VizFrame", "DetectFn", "frame_ids", "check_sources", "viz_frames",
           "gt_part_locations", "DEFAULT_FRAMES"]

DEFAULT_FRAMES = 4  # frames drawn when --frames is not given (the first ones of the split)

#: ``detect(points (N, 4), calib=, image_size=(h, w), frame_id=) -> Detections`` of one
#: frame (LiDAR boxes; stage-I ``point_coords`` / ``point_part_locs`` / ``point_seg_scores``
#: and ``proposals`` drawn when present), e.g. ``parta2.engine.inference.Detector.detect``
DetectFn = Callable[..., Detections]


@dataclass
class VizFrame:
    """One frame ready to draw (numpy, LiDAR frame).

    Attributes:
        frame_id: KITTI id.
        points: (N, 3+C) points drawn.
        gt_boxes: (M, 7) labelled boxes (all classes but DontCare).
        gt_names: M class names.
        pred_boxes / pred_scores / pred_names: (K, 7) / (K,) / K, or None when
            there is no detection source.
        part_locs: (N, 3) part locations of ``points`` (predicted, or GT ones
            with NaN outside GT boxes), or None.
        fg_scores: (N,) foreground probabilities (predicted, or 1 inside a GT box).
        proposals: (R, 7) stage-I proposals, or None.
        point_cloud_range: (6,) the view.
        title: caption of the picture.
    """

    frame_id: str
    points: np.ndarray
    gt_boxes: np.ndarray
    gt_names: list[str]
    pred_boxes: np.ndarray | None = None
    pred_scores: np.ndarray | None = None
    pred_names: list[str] | None = None
    part_locs: np.ndarray | None = None
    fg_scores: np.ndarray | None = None
    proposals: np.ndarray | None = None
    point_cloud_range: tuple[float, ...] | None = None
    title: str = ""


def frame_ids(root: Path, split: str, frames: str | None) -> list[str]:
    """The ids to draw: the comma list ``frames`` or the first few of ``split``."""
    from parta2.data.kitti.frame import split_dir_and_ids

    if frames:
        ids = [f.strip() for f in frames.split(",") if f.strip()]
        if not ids:
            raise ConfigError(f"--frames {frames!r} names no frame")
        return ids
    _, ids = split_dir_and_ids(root, split)
    if not ids:
        raise DataFormatError(f"{root}: split {split!r} is empty")
    return ids[:DEFAULT_FRAMES]


def gt_part_locations(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth part locations: ``(part (N, 3) NaN outside every box, inside (N,) float 0/1)``."""
    from parta2.geometry import points_in_boxes
    from parta2.geometry.coders import part_location_targets

    part = np.full((len(points), 3), np.nan)
    if len(points) == 0 or len(boxes) == 0:
        return part, np.zeros(len(points))
    pts = torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float64))
    bx = torch.from_numpy(np.asarray(boxes, np.float64))
    idx = points_in_boxes(pts, bx)  # (N,) first box index or -1
    inside = idx >= 0
    if bool(inside.any()):
        part[inside.numpy()] = part_location_targets(pts[inside], bx[idx[inside]],
                                                     clamp=True).numpy()
    return part, inside.numpy().astype(np.float64)


def _read_frame(data_dir: Path, frame_id: str, point_dims: int | None = None,
                intensity_max: float = 1.0):
    """``(points (N, 4), calib, image_size, gt objects without DontCare)`` of one frame."""
    from parta2.data.kitti.frame import read_frame_files

    points, calib, size, annos = read_frame_files(data_dir, frame_id, point_dims, intensity_max)
    return points, calib, size, [o for o in (annos or []) if o.type != "DontCare"]


def _read_custom_frame(root: Path, frame_id: str, point_dims: int | None,
                       intensity_max: float | None):
    """``(points (N, 4), gt boxes (M, 7), names)`` of a camera-free frame (no labels: none)."""
    from parta2.data.custom import point_file, read_custom_points, read_lidar_label

    where = f"frame {frame_id} ({root})"
    try:
        points = read_custom_points(point_file(root, frame_id), point_dims,
                                    0.0 if intensity_max is None else intensity_max)
        label = root / "labels" / f"{frame_id}.txt"
        gt = read_lidar_label(label) if label.is_file() else None
    except FileNotFoundError as exc:
        raise DataFormatError(f"{where}: missing file {exc.filename or exc}") from exc
    if gt is None:
        return points, np.zeros((0, 7)), []
    return points, gt.boxes, list(gt.names)


def _read_results(det_dir: Path, frame_id: str, calib):
    """``(boxes (K, 7), scores (K,), names)`` from a KITTI result file (none if absent)."""
    from parta2.data.kitti import read_label
    from parta2.data.kitti.frame import objects_to_lidar_boxes

    path = det_dir / f"{frame_id}.txt"
    if not path.is_file():
        print(f"parta2 viz: {path} not found: frame {frame_id} drawn without detections")
        return np.zeros((0, 7)), np.zeros(0), []
    if calib is None:  # the camera-free layout's result files: LiDAR boxes, score last
        from parta2.data.custom import read_lidar_label

        res = read_lidar_label(path, with_score=True)
        return res.boxes, res.scores, list(res.names)
    objects = [o for o in read_label(path, with_score=True) if o.type != "DontCare"]
    scores = np.array([np.nan if o.score is None else o.score for o in objects], np.float64)
    return objects_to_lidar_boxes(objects, calib), scores, [o.type for o in objects]


def _cropped(points: np.ndarray, calib, size, point_cloud_range: Sequence[float]) -> np.ndarray:
    """The points in the camera FOV and the range (what a KITTI test frame keeps)."""
    from parta2.data.pipeline import fov_mask, range_mask

    if len(points) == 0:
        return points
    if calib is None:
        return points[range_mask(points, point_cloud_range)]
    return points[fov_mask(points, calib, size) & range_mask(points, point_cloud_range)]


def check_sources(detect: bool, det_dir: str | None, min_score: float) -> None:
    """Raise ConfigError for detection sources :func:`viz_frames` refuses (callers check
    before building a detector).

    Args:
        detect: whether a detect function will be given.
    """
    if detect and det_dir:
        raise ConfigError("parta2 viz: give either --checkpoint or --det, not both")
    if not (math.isfinite(min_score) and min_score >= 0):
        raise ConfigError(f"parta2 viz: --score-threshold must be a finite number >= 0, "
                          f"got {min_score}")
    if det_dir and not Path(det_dir).is_dir():
        raise ConfigError(f"parta2 viz: --det {det_dir}: not a folder")


def viz_frames(root: Path, split: str, ids: Sequence[str], detect: DetectFn | None = None,
               det_dir: str | None = None, min_score: float = 0.0,
               point_cloud_range: Sequence[float] | None = None,
               point_dims: int | None = None,
               intensity_max: float | None = None) -> Iterator[VizFrame]:
    """The frames ``ids`` of ``root``/``split`` with detections from ``detect`` or ``det_dir``.

    ``min_score`` drops the detections scoring below it from the picture (the title says
    so); 0 draws every detection the model or the result file gives.
    ``point_cloud_range``: the view and crop ``(x0, y0, z0, x1, y1, z1)`` (the detector's
    input range; default ``DataConfig``'s). A camera-free root (``parta2.data.custom``:
    ``points/``, ``labels/``) is drawn without a FOV crop, its result files read as LiDAR
    boxes; ``point_dims``, ``intensity_max``: how point files are read (``data.point_dims``,
    ``data.intensity_max``; a detector's config gives them; without one a camera-free
    frame's intensity is not needed and not read).

    Raises:
        ConfigError: see :func:`check_sources`.
        DataFormatError: a frame's files are missing or malformed.
    """
    from parta2.data.config import DataConfig
    from parta2.data.custom import resolve_format
    from parta2.data.kitti.frame import objects_to_lidar_boxes, split_dir_and_ids

    check_sources(detect is not None, det_dir, min_score)
    custom = resolve_format(root, "auto") == "custom"
    try:
        data_dir, _ = split_dir_and_ids(root, split)
    except DataFormatError:
        data_dir = Path(root) / ("testing" if split == "test" else "training")
    pcr = tuple(point_cloud_range if point_cloud_range is not None
                else DataConfig().point_cloud_range)

    for fid in ids:
        if custom:
            points, gt, gt_names = _read_custom_frame(Path(root), fid, point_dims, intensity_max)
            calib, size = None, None
        else:
            points, calib, size, objects = _read_frame(data_dir, fid, point_dims,
                                                       1.0 if intensity_max is None
                                                       else intensity_max)
            gt, gt_names = objects_to_lidar_boxes(objects, calib), [o.type for o in objects]
        vf = VizFrame(frame_id=fid, points=points, gt_boxes=gt, gt_names=gt_names,
                      point_cloud_range=pcr)
        if detect is not None:
            det = detect(points, calib=calib, image_size=size, frame_id=fid)
            vf.pred_boxes = det.boxes.double().numpy()
            vf.pred_scores = det.scores.double().numpy()
            vf.pred_names = det.label_names
            vf.proposals = None if det.proposals is None else det.proposals.double().numpy()
            if det.point_coords is not None and len(det.point_coords):
                vf.points = det.point_coords.double().numpy()
                vf.part_locs = _opt(det.point_part_locs)
                vf.fg_scores = _opt(det.point_seg_scores)
            else:
                vf.points = _cropped(points, calib, size, pcr)
            _drop_low_scores(vf, min_score)
            colour = "predicted part locations" if vf.part_locs is not None else "height"
            vf.title = (f"{fid}: {len(gt)} GT (green), {len(vf.pred_boxes)} detections"
                        f"{_above(min_score)}; colour = {colour}")
        else:
            vf.points = _cropped(points, calib, size, pcr)
            vf.part_locs, vf.fg_scores = gt_part_locations(vf.points, gt)
            if det_dir:
                vf.pred_boxes, vf.pred_scores, vf.pred_names = _read_results(Path(det_dir), fid,
                                                                             calib)
                _drop_low_scores(vf, min_score)
            n_det = ("" if vf.pred_boxes is None
                     else f", {len(vf.pred_boxes)} detections{_above(min_score)}")
            vf.title = f"{fid}: {len(gt)} GT (green){n_det}; colour = GT part locations"
        yield vf


def _drop_low_scores(vf: VizFrame, min_score: float) -> None:
    """Keep the detections of ``vf`` scoring at least ``min_score`` (in place)."""
    if min_score <= 0 or vf.pred_boxes is None or vf.pred_scores is None:
        return
    keep = vf.pred_scores >= min_score
    vf.pred_boxes, vf.pred_scores = vf.pred_boxes[keep], vf.pred_scores[keep]
    if vf.pred_names is not None:
        vf.pred_names = [n for n, k in zip(vf.pred_names, keep, strict=True) if k]


def _above(min_score: float) -> str:
    return f" (score >= {min_score:g})" if min_score > 0 else ""


def _opt(t) -> np.ndarray | None:
    return None if t is None else t.detach().double().cpu().numpy()
