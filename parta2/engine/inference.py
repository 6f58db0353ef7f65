"""Inference on raw point clouds: the :class:`Detector` API.

>>> from parta2 import Detector
>>> det = Detector.from_checkpoint("runs/x/checkpoints/best.pt")
>>> out = det.detect(points)            # (N, 4) float32 x, y, z, intensity, LiDAR frame
>>> out.boxes, out.scores, out.label_names

A point cloud goes through the same path as a test frame of the checkpoint's
data config: camera-FOV crop (only when a calibration is given and the config
crops; without one every point in range is used), range crop, voxelisation
(``parta2.data.pipeline``), then the model in eval mode.

:func:`detections_to_json` is the LiDAR-frame JSON that ``parta2 detect``
(``parta2.cli.detect``) writes: ``{"source", "frame": "lidar", "box_format":
"x y z dx dy dz heading", "boxes", "scores", "labels", "names"}``.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from parta2.engine.build import model_from_checkpoint
from parta2.engine.config import Config
from parta2.engine.threads import ThreadGovernor
from parta2.machine import apply_malloc_policy
from parta2.structures import Detections, Frame

__all__ = ["Detector", "DetectWarning", "detections_to_json"]


class DetectWarning(UserWarning):
    """Something about a point cloud given to :class:`Detector` the caller should know:
    dropped NaN/inf rows, or why there are 0 detections (no point left to look at)."""


class Detector:
    """A trained model plus the data config it expects (see the module doc)."""

    def __init__(self, model: nn.Module, cfg: Config, device: torch.device | None = None) -> None:
        apply_malloc_policy()  # reuse freed large blocks frame after frame (parta2.machine)
        self.model = model.eval()
        self.cfg = cfg
        self.device = (torch.device(device) if device is not None
                       else next(model.parameters()).device)
        self._governor: ThreadGovernor | None = None  # made at the first CPU frame

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device | None = None,
                        **kwargs: Any) -> Detector:
        """Load ``path`` (a parta2 checkpoint) on ``device`` (default cuda if available)."""
        model, cfg = model_from_checkpoint(path, device, **kwargs)
        return cls(model, cfg)

    @classmethod
    def from_openpcdet(cls, path: str | Path, config: str | Path | None = None,
                       device: str | torch.device | None = None) -> Detector:
        """A trained OpenPCDet Part-A2 checkpoint (``PartA2.yaml`` or ``PartA2_free.yaml``;
        the preset is read from its keys unless ``config`` names one), converted on load
        (:mod:`parta2.engine.openpcdet`)."""
        from parta2.engine.distributed import pick_device
        from parta2.engine.openpcdet import model_from_openpcdet

        model, cfg, _ = model_from_openpcdet(path, config)
        dev = pick_device(str(device) if device is not None else None)
        return cls(model.to(dev), cfg)

    @property
    def class_names(self) -> list[str]:
        return self.cfg.class_names

    def prepare(self, points, calib=None, image_size: tuple[int, int] | None = None,
                frame_id: str = "") -> Frame:
        """The cropped test :class:`Frame` of a raw point cloud (what :meth:`detect` feeds).

        Rows with a NaN/inf value are dropped with a :class:`DetectWarning` giving the count;
        a cloud left with no point in range warns why (see :meth:`detect`).

        Raises:
            DataFormatError: not an (N, C>=3) array of real numbers (complex, boolean,
                object arrays are refused).
        """
        frame, _ = self._prepare(points, calib, image_size, frame_id, stacklevel=3)
        return frame

    def _prepare(self, points, calib, image_size, frame_id: str,
                 stacklevel: int) -> tuple[Frame, str | None]:
        """``(frame, why)``: ``why`` says why no point is left (None when some are)."""
        from parta2.data.kitti import DEFAULT_IMAGE_SIZE
        from parta2.data.pipeline import crop_frame, fov_mask
        from parta2.data.pointcloud_io import check_point_array

        where = frame_id or "detect"
        pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
        check_point_array(pts, f"{where}: points")
        n_in = pts.shape[0]
        cloud = np.zeros((n_in, 4), np.float32)
        with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf: dropped
            cloud[:, : min(4, pts.shape[1])] = pts[:, :4]
        finite = np.isfinite(cloud).all(axis=1)
        n_bad = int(n_in - finite.sum())
        if n_bad and n_bad < n_in:  # all of them: the 0-detections warning says so
            warnings.warn(f"{where}: dropped {n_bad} of {n_in} points with NaN/inf values",
                          DetectWarning, stacklevel=stacklevel)
        cloud = cloud[finite]
        size = tuple(image_size) if image_size is not None else tuple(DEFAULT_IMAGE_SIZE)
        frame = Frame(frame_id=frame_id, points=cloud, calib=calib, image_size=size)
        fov = calib is not None and self.cfg.data.fov_crop and len(cloud)
        if fov:
            frame = dataclasses.replace(frame, points=cloud[fov_mask(cloud, calib, size)])
        n_fov = len(frame.points)
        frame = crop_frame(frame, self.cfg.data, training=False)
        why = None
        if len(frame.points) == 0:
            if n_in == 0:
                why = "the point cloud is empty"
            elif not len(cloud):
                why = f"all {n_in} points have NaN/inf values"
            elif fov and n_fov == 0:
                why = (f"none of the {len(cloud)} points is inside the camera's field of view "
                       "(the config's fov_crop, with the given calibration)")
            else:
                rng = [float(v) for v in self.cfg.data.point_cloud_range]
                why = (f"none of the {n_fov} points is inside the model's point_cloud_range "
                       f"{rng} (x, y, z min then max, LiDAR frame, metres)")
        return frame, why

    @torch.no_grad()
    def detect(self, points, calib=None, image_size: tuple[int, int] | None = None,
               frame_id: str = "") -> Detections:
        """Detections of one point cloud.

        Args:
            points: (N, C>=3) real array, columns ``x, y, z, intensity`` (numpy or
                torch; (N, 3) gets intensity 0, columns past the 4th are ignored),
                LiDAR frame. Rows with a NaN/inf value are dropped with a
                :class:`DetectWarning` giving the count.
            calib: optional KITTI ``Calibration``: enables the camera-FOV crop
                of the config (as in training on KITTI).
            image_size: ``(height, width)`` for that crop (default 375 x 1242).
        Returns:
            ``Detections`` on the CPU (LiDAR boxes, scores, labels, class names,
            stage-I point outputs); empty if no point is left — an empty cloud,
            every point NaN/inf, none in the camera FOV or in ``point_cloud_range``
            — and then a :class:`DetectWarning` says which.
        Raises:
            DataFormatError: not an (N, C>=3) array of real numbers.
        """
        frame, why = self._prepare(points, calib, image_size, frame_id, stacklevel=4)
        if len(frame.points) == 0:
            warnings.warn(f"{frame_id or 'detect'}: 0 detections: {why}", DetectWarning,
                          stacklevel=3)  # 1 this, 2 torch.no_grad's wrapper, 3 the caller
            return _empty(self.class_names, frame_id)
        det = self._run(frame)
        det.frame_id = frame_id
        return det

    def _run(self, frame: Frame) -> Detections:
        """The model on a prepared, non-empty frame; detections on the CPU."""
        from parta2.data.pipeline import collate

        batch = collate([frame], self.cfg.data, training=False)
        if self.device.type != "cpu":
            return self.model(batch.to(self.device))[0].to("cpu")
        if self._governor is None:  # the threads the process has at its first frame
            self._governor = ThreadGovernor()
        with self._governor.applied():  # the cores the other processes leave free
            return self.model(batch)[0]


def _empty(names: list[str], frame_id: str) -> Detections:
    return Detections(boxes=torch.zeros(0, 7), scores=torch.zeros(0),
                      labels=torch.zeros(0, dtype=torch.int64), names=list(names),
                      frame_id=frame_id)


def detections_to_json(det: Detections, source: str) -> dict:
    """LiDAR-frame JSON of one frame's detections."""
    return {
        "source": source,
        "frame": "lidar",
        "box_format": "x y z dx dy dz heading",
        "boxes": det.boxes.double().tolist(),
        "scores": det.scores.double().tolist(),
        "labels": det.labels.tolist(),
        "names": det.label_names,
    }
