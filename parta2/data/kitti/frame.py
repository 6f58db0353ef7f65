"""The KITTI file boundary: a frame's files -> :class:`~parta2.structures.Frame`, and
label objects <-> LiDAR boxes, each conversion written once.

- :func:`load_raw_frame` reads one frame of a KITTI-layout split (velodyne, calib,
  label_2, image size) and converts its labels to LiDAR boxes;
- :func:`objects_to_lidar_boxes`: KITTI label objects (camera frame: bottom-face
  centre ``location``, ``h w l``, ``rotation_y``) -> (M, 7) LiDAR boxes
  (``parta2.geometry.boxes_camera_to_lidar``);
- :func:`lidar_boxes_to_label_fields`: (M, 7) LiDAR boxes -> the label fields
  ``location, dimensions, rotation_y, alpha`` (``parta2.geometry.boxes_lidar_to_camera``;
  ``alpha = rotation_y - atan2(x, z)`` of the camera-frame location, wrapped to
  [-pi, pi) by ``parta2.geometry.limit_period``: KITTI's observation angle). The
  synthetic labels and the result files both come from it;
- :func:`detections_to_kitti`: a frame's detections -> the ``KittiObject`` s of its
  result file (the 2D box from ``parta2.data.kitti.projection``).

Shape shorthand: M boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from parta2.data.kitti.calibration import Calibration, read_calib
from parta2.data.kitti.io import KittiObject, image_size, read_label, read_split
from parta2.data.kitti.projection import project_lidar_boxes
from parta2.data.pipeline import fov_mask, range_mask
from parta2.data.pointcloud_io import frame_file_errors, read_bin, scale_intensity
from parta2.errors import DataFormatError
from parta2.geometry import boxes_camera_to_lidar, boxes_lidar_to_camera, limit_period
from parta2.structures import Detections, Frame

__all__ = [
    "LabelFields",
    "objects_to_lidar_boxes",
    "lidar_boxes_to_label_fields",
    "detections_to_kitti",
    "read_frame_files",
    "load_raw_frame",
    "split_dir_and_ids",
    "kitti_difficulty",
]

# KITTI difficulty (shared/specs/kitti-eval.md §2; the devkit ignores height <= MIN_HEIGHT)
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)


# --------------------------------------------------------------------------- boxes


class LabelFields(NamedTuple):
    """KITTI label fields of M LiDAR boxes, float64, rectified camera frame:
    ``location`` (M, 3) bottom-face centre, ``dimensions`` (M, 3) ``h, w, l``,
    ``rotation_y`` (M,), ``alpha`` (M,) in [-pi, pi)."""

    location: np.ndarray
    dimensions: np.ndarray
    rotation_y: np.ndarray
    alpha: np.ndarray


def objects_to_lidar_boxes(objects: Sequence[KittiObject], calib: Calibration) -> np.ndarray:
    """KITTI label objects (camera frame) -> (M, 7) float64 LiDAR boxes."""
    if not objects:
        return np.zeros((0, 7))
    cam = np.array([[*o.location, o.dimensions[2], o.dimensions[0], o.dimensions[1],
                     o.rotation_y] for o in objects], dtype=np.float64)  # (M, 7) x y z l h w ry
    return boxes_camera_to_lidar(torch.from_numpy(cam), calib).numpy()


def lidar_boxes_to_label_fields(boxes, calib: Calibration) -> LabelFields:
    """(M, 7) LiDAR boxes (numpy or CPU torch, computed in float64) -> :class:`LabelFields`."""
    cam = boxes_lidar_to_camera(torch.as_tensor(boxes, dtype=torch.float64), calib)  # x y z l h w ry
    alpha = limit_period(cam[:, 6] - torch.atan2(cam[:, 0], cam[:, 2]))  # KITTI's definition
    cam = cam.numpy()
    return LabelFields(cam[:, :3], cam[:, [4, 5, 3]], cam[:, 6], alpha.numpy())


def detections_to_kitti(det: Detections, calib: Calibration,
                        image_size: tuple[int, int]) -> list[KittiObject]:
    """One frame's LiDAR detections -> ``KittiObject`` s in the rectified camera frame.

    Args:
        det: (K, 7) LiDAR boxes, scores, labels 1..K (``det.names``).
        calib: the frame's ``Calibration``.
        image_size: ``(height, width)`` for clipping the 2D boxes.
    Returns:
        K objects (truncated/occluded -1, as detections have none).
    """
    k = len(det)
    if k == 0:
        return []
    boxes = det.boxes.detach().cpu().double()  # (K, 7) LiDAR
    fields = lidar_boxes_to_label_fields(boxes, calib)
    proj = project_lidar_boxes(boxes, calib, image_size)
    # a box with nothing in front of the camera gets an empty 2D box (it matches nothing)
    bbox = np.where(proj.in_view[:, None], proj.clipped, 0.0)  # (K, 4)
    scores = det.scores.detach().cpu().double().tolist()
    names = det.label_names
    return [
        KittiObject(type=names[i], truncated=-1.0, occluded=-1, alpha=fields.alpha[i],
                    bbox=bbox[i], dimensions=fields.dimensions[i], location=fields.location[i],
                    rotation_y=fields.rotation_y[i], score=scores[i])
        for i in range(k)
    ]


# --------------------------------------------------------------------------- frames


def kitti_difficulty(
    height_px: np.ndarray, occluded: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """(M,) int64: the easiest KITTI level 0/1/2 a box qualifies for, -1 for none."""
    diff = np.full(len(height_px), -1, dtype=np.int64)
    for level in (2, 1, 0):  # 3 levels, hardest first so the easiest wins
        ok = ((height_px > MIN_HEIGHT[level]) & (occluded <= MAX_OCCLUSION[level])
              & (truncated <= MAX_TRUNCATION[level]))
        diff[ok] = level
    return diff


def split_dir_and_ids(root: Path, split: str) -> tuple[Path, list[str]]:
    """``(data_dir, ids)``: ``ROOT/testing`` for split ``test`` else ``ROOT/training``,
    and the ids of ``ImageSets/{split}.txt``."""
    root = Path(root)
    split_file = root / "ImageSets" / f"{split}.txt"
    if not split_file.is_file():
        raise DataFormatError(
            f"{split_file}: split file not found (is {root} a KITTI-layout root?)"
        )
    data_dir = root / ("testing" if split == "test" else "training")
    return data_dir, read_split(split_file)


def read_frame_files(data_dir: Path, frame_id: str, point_dims: int | None = None,
                     intensity_max: float = 1.0,
                     ) -> tuple[np.ndarray, Calibration, tuple[int, int], list[KittiObject] | None]:
    """The files of one frame as they are: ``(points (N, 4) float32, calib, image size
    (height, width), label objects)``; the labels are None without a ``label_2`` folder
    (``testing``), and a missing label file inside one is an error. The velodyne file is
    read with ``point_dims`` values per point and its intensity scaled by
    ``intensity_max`` (``parta2.data.pointcloud_io``: ``data.point_dims``,
    ``data.intensity_max``).

    Raises:
        DataFormatError: a missing or malformed file, naming the frame and the file.
    """
    data_dir = Path(data_dir)
    with frame_file_errors(f"frame {frame_id} ({data_dir})"):
        velodyne = data_dir / "velodyne" / f"{frame_id}.bin"
        points = scale_intensity(read_bin(velodyne, point_dims, allow_nonfinite=False),
                                 intensity_max, str(velodyne))
        calib = read_calib(data_dir / "calib" / f"{frame_id}.txt")
        size = image_size(data_dir, frame_id)
        label_path = data_dir / "label_2" / f"{frame_id}.txt"
        annos = read_label(label_path) if label_path.parent.is_dir() else None
    return points, calib, size, annos


def load_raw_frame(
    data_dir: Path, frame_id: str, classes: Sequence[str], fov_crop: bool = True,
    point_cloud_range: Sequence[float] | None = None, point_dims: int | None = None,
    intensity_max: float = 1.0,
) -> tuple[Frame, np.ndarray]:
    """Read one frame: velodyne, calib, label_2 (absent for ``testing``), the image size
    (``image_2`` PNG header, else 1242 x 375); the labels of ``classes`` -> LiDAR boxes
    (the other non-DontCare ones -> obstacles); the camera-FOV crop.

    Args:
        data_dir: ``ROOT/training`` or ``ROOT/testing``.
        classes: target classes (label k = ``classes[k-1]``).
        fov_crop: drop points outside the camera FOV.
        point_cloud_range: if given, a frame with no point inside it is an error.
        point_dims, intensity_max: how the velodyne file is read (:func:`read_frame_files`).
    Returns:
        ``(frame, obstacles)``: the Frame (float32 ``gt_boxes``, ``num_points_in_gt`` -1)
        and the (K, 7) float32 LiDAR boxes of the non-target, non-DontCare labelled objects.
    Raises:
        DataFormatError: naming the frame.
    """
    where = f"frame {frame_id} ({data_dir})"
    points, calib, size, annos = read_frame_files(data_dir, frame_id, point_dims, intensity_max)
    objects = [o for o in (annos or []) if o.type != "DontCare"]
    bad = [o for o in objects if not (np.isfinite(o.dimensions).all() and (o.dimensions > 0).all())]
    if bad:
        raise DataFormatError(
            f"{where}: {len(bad)} labelled box(es) of zero/negative size, "
            f"e.g. {bad[0].type} with h w l = {bad[0].dimensions.tolist()}"
        )
    targets = [o for o in objects if o.type in classes]
    others = [o for o in objects if o.type not in classes]
    if fov_crop:
        points = points[fov_mask(points, calib, size)]
    if point_cloud_range is not None and not range_mask(points, point_cloud_range).any():
        raise DataFormatError(
            f"{where}: no point inside point_cloud_range {list(point_cloud_range)}"
            + (" after the camera-FOV crop" if fov_crop else "")
        )
    m = len(targets)
    frame = Frame(
        frame_id=frame_id,
        points=points,
        gt_boxes=objects_to_lidar_boxes(targets, calib).astype(np.float32),
        gt_names=np.array([o.type for o in targets], dtype="<U32").reshape(m),
        gt_labels=np.array([list(classes).index(o.type) + 1 for o in targets], np.int64).reshape(m),
        difficulty=kitti_difficulty(
            np.array([o.height_px for o in targets], np.float64).reshape(m),
            np.array([o.occluded for o in targets], np.int64).reshape(m),
            np.array([o.truncated for o in targets], np.float64).reshape(m),
        ),
        occlusion=np.array([o.occluded for o in targets], np.int64).reshape(m),
        truncation=np.array([o.truncated for o in targets], np.float32).reshape(m),
        num_points_in_gt=np.full(m, -1, np.int64),
        calib=calib,
        image_size=size,
        annos=annos,
    )
    return frame, objects_to_lidar_boxes(others, calib).astype(np.float32)
