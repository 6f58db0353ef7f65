"""Label conversion between KITTI ``label_2`` (camera frame, needs the calibration) and the
camera-free layout's label files (LiDAR frame): ``parta2 convert-labels``.

- KITTI -> camera-free: every object but DontCare becomes ``x y z dx dy dz heading
  class`` through ``parta2.data.kitti.frame.objects_to_lidar_boxes`` (the one place the
  ``h w l`` / bottom-centre / ``rotation_y`` conversion is written). A result file
  (16 fields) keeps its score as a 9th field.
- camera-free -> KITTI: ``lidar_boxes_to_label_fields`` (location, dimensions,
  rotation_y, alpha); the 2D box is the projected 3D box clipped to the image
  (``parta2.data.kitti.projection``; 0 0 0 0 for a box wholly outside it), truncation the
  share of the projection outside the image, occlusion 0 (a LiDAR label does not know
  it). The image size is 1242 x 375 unless given.

Both directions round-trip: the 3D fields come back to the written precision (tested).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from parta2.data.custom import read_lidar_label, write_lidar_label
from parta2.data.kitti.calibration import read_calib
from parta2.data.kitti.frame import lidar_boxes_to_label_fields, objects_to_lidar_boxes
from parta2.data.kitti.io import DEFAULT_IMAGE_SIZE, KittiObject, write_label
from parta2.data.kitti.projection import project_lidar_boxes
from parta2.errors import DataFormatError

__all__ = ["kitti_to_lidar_labels", "lidar_to_kitti_labels", "convert_label_folder"]


def kitti_to_lidar_labels(label_path: Path, calib_path: Path, out_path: Path) -> tuple[int, int]:
    """One KITTI label / result file -> a camera-free one; ``(boxes written, DontCare dropped)``."""
    from parta2.data.kitti.io import read_label

    objects = read_label(label_path)
    kept = [o for o in objects if o.type != "DontCare"]
    calib = read_calib(calib_path)
    boxes = objects_to_lidar_boxes(kept, calib)
    scored = [o.score is not None for o in kept]
    if any(scored) and not all(scored):
        raise DataFormatError(f"{label_path}: some lines have a score and some not")
    scores = [o.score for o in kept] if kept and all(scored) else None
    write_lidar_label(out_path, boxes, [o.type for o in kept], scores)
    return len(kept), len(objects) - len(kept)


def lidar_to_kitti_labels(label_path: Path, calib_path: Path, out_path: Path,
                          image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                          precision: int = 4) -> int:
    """One camera-free label / result file -> a KITTI one (module doc); boxes written."""
    first = next((ln.split() for ln in Path(label_path).read_text().splitlines()
                  if ln.strip() and not ln.startswith("#")), [])
    labels = read_lidar_label(label_path, with_score=len(first) == 9)
    calib = read_calib(calib_path)
    fields = lidar_boxes_to_label_fields(labels.boxes, calib)
    proj = project_lidar_boxes(labels.boxes, calib, image_size)
    bbox = np.where(proj.in_view[:, None], proj.clipped, 0.0)
    trunc = np.where(proj.in_view, np.clip(proj.truncation, 0.0, 1.0), 1.0)
    objects = [
        KittiObject(type=str(labels.names[i]), truncated=float(trunc[i]), occluded=0,
                    alpha=float(fields.alpha[i]), bbox=bbox[i], dimensions=fields.dimensions[i],
                    location=fields.location[i], rotation_y=float(fields.rotation_y[i]),
                    score=None if labels.scores is None else float(labels.scores[i]))
        for i in range(len(labels))
    ]
    write_label(out_path, objects, precision=precision)
    return len(objects)


def convert_label_folder(src: Path, calib_dir: Path, out: Path, to: str,
                         ids: Sequence[str] | None = None,
                         image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> str:
    """Convert every ``*.txt`` of ``src`` (or the ``ids``) into ``out``; ``to`` is
    ``"custom"`` (from KITTI) or ``"kitti"`` (from camera-free labels). Each frame needs
    ``calib_dir/<id>.txt``. Returns a one-line summary.

    Raises:
        FileNotFoundError: a missing folder, label or calibration file (named).
        DataFormatError: a malformed file (``file:line``), ``src`` == ``out``.
    """
    src, calib_dir, out = Path(src), Path(calib_dir), Path(out)
    for d, flag in ((src, "--labels"), (calib_dir, "--calib")):
        if not d.is_dir():
            raise FileNotFoundError(2, f"folder not found ({flag})", str(d))
    if out.exists() and out.resolve() == src.resolve():
        raise DataFormatError(f"--out {out} is the --labels folder: write elsewhere")
    ids = list(ids) if ids is not None else sorted(p.stem for p in src.glob("*.txt"))
    if not ids:
        raise DataFormatError(f"{src}: no label files (*.txt)")
    missing = [calib_dir / f"{i}.txt" for i in ids if not (calib_dir / f"{i}.txt").is_file()]
    if missing:
        raise FileNotFoundError(2, f"{len(missing)} of {len(ids)} frames have no calibration, "
                                   "e.g.", str(missing[0]))
    out.mkdir(parents=True, exist_ok=True)
    boxes = dropped = 0
    for i in ids:
        label, calib, target = src / f"{i}.txt", calib_dir / f"{i}.txt", out / f"{i}.txt"
        if to == "custom":
            n, d = kitti_to_lidar_labels(label, calib, target)
            boxes, dropped = boxes + n, dropped + d
        elif to == "kitti":
            boxes += lidar_to_kitti_labels(label, calib, target, image_size)
        else:
            raise ValueError(f"to must be 'custom' or 'kitti', got {to!r}")
    note = f", {dropped} DontCare regions dropped" if dropped else ""
    frame = "camera-free LiDAR-frame" if to == "custom" else "KITTI camera-frame"
    return f"converted {len(ids)} label files ({boxes} boxes{note}) to {frame} labels in {out}"

