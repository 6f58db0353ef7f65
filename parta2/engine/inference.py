"""Inference on raw point clouds: the :class:`Detector` API and ``parta2 detect``.

>>> from parta2 import Detector
>>> det = Detector.from_checkpoint("runs/x/checkpoints/best.pt")
>>> out = det.detect(points)            # (N, 4) float32 x, y, z, intensity, LiDAR frame
>>> out.boxes, out.scores, out.label_names

A point cloud goes through the same path as a test frame of the checkpoint's
data config: camera-FOV crop (only when a calibration is given and the config
crops; without one every point in range is used), range crop, voxelisation
(``parta2.data.pipeline``), then the model in eval mode.

``parta2 detect --checkpoint CKPT FILE... --out DIR [--calib FILE] [--format
kitti|json]`` reads .bin/.npy/.pcd files (``parta2.data.pointcloud_io``) and
writes one file per input named after it: a KITTI result file
(camera frame; needs ``--calib``) or JSON (LiDAR frame: ``{"source",
"frame": "lidar", "box_format": "x y z dx dy dz heading", "boxes", "scores",
"labels", "names"}``). Asked for KITTI without a calibration it writes JSON
and says so.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from parta2.engine.checkpoint import load_checkpoint, load_model_state
from parta2.engine.config import Config, config_from_dict
from parta2.errors import CheckpointError, ConfigError, DataFormatError
from parta2.structures import Detections, Frame

__all__ = ["Detector", "model_from_checkpoint", "detect_from_args"]


def model_from_checkpoint(
    path: str | Path, device: str | torch.device | None = None,
    build_model: Callable[[Config], nn.Module] | None = None,
) -> tuple[nn.Module, Config]:
    """The eval-mode model of a checkpoint and its run config.

    Args:
        device: default cuda if available, else cpu.
        build_model: ``(cfg) -> nn.Module`` (default ``parta2.model.build_model``).
    Raises:
        CheckpointError: unreadable checkpoint, a config this parta2 cannot read,
            or weights that do not fit the model.
    """
    from parta2.engine.distributed import pick_device

    ckpt = load_checkpoint(path)
    try:
        cfg = config_from_dict(ckpt["config"])
    except ConfigError as exc:
        raise CheckpointError(f"{path}: the checkpoint's config is not valid here: {exc}") from exc
    if list(ckpt["class_names"]) != cfg.class_names:
        raise CheckpointError(f"{path}: class names {ckpt['class_names']} differ from the "
                              f"config's {cfg.class_names}")
    if build_model is None:
        from parta2.engine.train import default_components

        build_model = default_components().build_model
    model = build_model(cfg)
    load_model_state(model, ckpt, source=path)
    device = pick_device(str(device) if device is not None else None)
    return model.to(device).eval(), cfg


class Detector:
    """A trained model plus the data config it expects (see the module doc)."""

    def __init__(self, model: nn.Module, cfg: Config, device: torch.device | None = None) -> None:
        self.model = model.eval()
        self.cfg = cfg
        self.device = device if device is not None else next(model.parameters()).device

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device | None = None,
                        **kwargs: Any) -> Detector:
        """Load ``path`` (a parta2 checkpoint) on ``device`` (default cuda if available)."""
        model, cfg = model_from_checkpoint(path, device, **kwargs)
        return cls(model, cfg)

    @property
    def class_names(self) -> list[str]:
        return self.cfg.class_names

    def prepare(self, points, calib=None, image_size: tuple[int, int] | None = None,
                frame_id: str = "") -> Frame:
        """The cropped test :class:`Frame` of a raw point cloud (what :meth:`detect` feeds)."""
        from parta2.data.kitti import DEFAULT_IMAGE_SIZE
        from parta2.data.pipeline import crop_frame, fov_mask

        pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise DataFormatError(f"detect: points must be (N, 4) x, y, z, intensity; got "
                                  f"{pts.shape}")
        cloud = np.zeros((pts.shape[0], 4), np.float32)
        cloud[:, : min(4, pts.shape[1])] = pts[:, :4]
        cloud = cloud[np.isfinite(cloud).all(axis=1)]
        size = tuple(image_size) if image_size is not None else tuple(DEFAULT_IMAGE_SIZE)
        frame = Frame(frame_id=frame_id, points=cloud, calib=calib, image_size=size)
        if calib is not None and self.cfg.data.fov_crop and len(cloud):
            frame = dataclasses.replace(frame, points=cloud[fov_mask(cloud, calib, size)])
        return crop_frame(frame, self.cfg.data, training=False)

    @torch.no_grad()
    def detect(self, points, calib=None, image_size: tuple[int, int] | None = None,
               frame_id: str = "") -> Detections:
        """Detections of one point cloud.

        Args:
            points: (N, 4) ``x, y, z, intensity`` (numpy or torch; (N, 3) gets
                intensity 0), LiDAR frame. Non-finite rows are dropped.
            calib: optional KITTI ``Calibration``: enables the camera-FOV crop
                of the config (as in training on KITTI).
            image_size: ``(height, width)`` for that crop (default 375 x 1242).
        Returns:
            ``Detections`` on the CPU (LiDAR boxes, scores, labels, class names,
            stage-I point outputs); empty if no point falls in the range.
        """
        from parta2.data.pipeline import collate

        frame = self.prepare(points, calib, image_size, frame_id)
        if len(frame.points) == 0:
            return _empty(self.class_names, frame_id)
        batch = collate([frame], self.cfg.data, training=False)
        det = self.model(batch.to(self.device))[0].to("cpu")
        det.frame_id = frame_id
        return det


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


def _output_names(inputs: list[Path]) -> list[str]:
    """One output stem per input: the file stem, or ``stem_ext`` where stems collide."""
    stems = [p.stem for p in inputs]
    return [s if stems.count(s) == 1 else f"{s}_{p.suffix.lstrip('.')}" for s, p in zip(stems, inputs)]


def detect_from_args(args) -> int:
    """``parta2 detect`` (see ``parta2.cli``)."""
    from parta2.data.kitti.frame import detections_to_kitti
    from parta2.data.pointcloud_io import read_points

    inputs = [Path(p) for p in args.inputs]
    for p in inputs:
        if not p.is_file():
            raise FileNotFoundError(f"no such point-cloud file: {p}")
    detector = Detector.from_checkpoint(args.checkpoint, device=args.device)
    calib = None
    if args.calib:
        from parta2.data.kitti import read_calib

        calib = read_calib(args.calib)
    fmt = args.format
    if fmt == "kitti" and calib is None:
        print("parta2 detect: no --calib given, so KITTI camera-frame labels cannot be written; "
              "writing LiDAR-frame JSON instead")
        fmt = "json"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for path, stem in zip(inputs, _output_names(inputs)):
        det = detector.detect(read_points(path), calib=calib, frame_id=stem)
        total += len(det)
        if fmt == "kitti":
            from parta2.data.kitti import DEFAULT_IMAGE_SIZE, write_label

            target = out / f"{stem}.txt"
            write_label(target, detections_to_kitti(det, calib, tuple(DEFAULT_IMAGE_SIZE)))
        else:
            target = out / f"{stem}.json"
            target.write_text(json.dumps(detections_to_json(det, str(path)), indent=1))
        print(f"{path}: {len(det)} detections -> {target}")
    print(f"{len(inputs)} file(s), {total} detections, written to {out}")
    return 0
