"""Run a model over a split: KITTI result files, the KITTI table, recall, part error.

``parta2 evaluate --checkpoint CKPT --data DIR --split val --out OUT`` writes

* ``OUT/data/NNNNNN.txt`` — one KITTI result file per frame (16 fields, score
  last; an empty file for a frame without detections), the LiDAR boxes
  converted to the camera frame with the frame's calibration
  (``geometry.boxes_lidar_to_camera``), the 2D box the projected box clipped to the
  camera's near plane and to the image (``data.kitti.projection``, as the synthetic
  labels; 0 0 0 0 for a box wholly behind the camera), ``alpha = rotation_y - atan2(x, z)`` of the camera-frame
  location, wrapped to [-pi, pi) (KITTI's observation angle, as in its label files;
  ``rotation_y + atan2(y, x)`` in LiDAR coordinates);
* ``OUT/kitti_table.txt`` — the familiar AP table (R11 and R40, strict and
  relaxed overlaps; ``parta2.eval.kitti``);
* ``OUT/metrics.json`` — ``{"split", "num_frames", "kitti": <parta2.eval.kitti
  result>, "recall": {class: <RecallAccumulator.result>}, "part_error":
  {class: <PartErrorAccumulator.result>}, "seconds_per_frame", "flat": {name:
  value}}``. ``flat`` names are ``Car/AP_R40/3d/moderate``,
  ``Car@relaxed/AP_R11/bev/easy``, ``recall/Car/0.7/100``,
  ``part_error/Car/mean`` — what training logs and ``train.best_metric`` picks from.

On the camera-free layout (``parta2.data.custom``: frames without a calibration whose
``annos`` are ``LidarLabels``) the result files are LiDAR-frame label lines with the score
last (``x y z dx dy dz heading class score``), and the metric is the camera-free one
(``parta2.eval.lidar``): ``metrics.json`` holds ``"lidar": {"range": ..., "points": ...}``
(3D / BEV AP by range band and by points in the box, each naming its definition), the
tables go to ``OUT/lidar_table.txt``, and ``flat`` names are ``Car/AP_R40/3d/moderate``
(points-in-box levels easy / moderate / hard) and ``Car/AP_R40/bev/0-30m`` (range bands).

Recall (paper Table 5, tab:recall) uses the class-agnostic stage-I proposals against the
class's GT boxes of difficulty easy or moderate; the part error (Table 14, tab:merror)
the stage-I points inside the class's GT boxes (``parta2.eval.recall``).
Frames the dataset skipped as bad are left out of every number.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from parta2.data.custom import LidarLabels, write_lidar_label
from parta2.data.kitti.frame import detections_to_kitti
from parta2.engine.build import default_components, model_from_checkpoint
from parta2.engine.threads import ThreadGovernor
from parta2.errors import ConfigError, DataFormatError
from parta2.eval.recall import PartErrorAccumulator, RecallAccumulator
from parta2.machine import apply_malloc_policy
from parta2.structures import Detections

__all__ = [
    "evaluate_model",
    "evaluate_checkpoint",
    "check_split_inputs",
    "flatten_metrics",
    "metric_names",
    "select_metric",
]

_DIFFS = ("easy", "moderate", "hard")


def metric_names(classes: list[str]) -> set[str]:
    """Every name :func:`flatten_metrics` can produce for these classes (for validating keys)."""
    from parta2.eval.lidar import LIDAR_METRICS, range_difficulty
    from parta2.eval.recall import IOU_THRESHOLDS, ROI_COUNTS

    bands = range_difficulty().levels
    names = set()
    for c in classes:
        for ap in ("AP_R11", "AP_R40"):
            names |= {f"{c}/{ap}/{m}/{b}" for m in LIDAR_METRICS for b in bands}
        for key in (c, f"{c}@relaxed"):
            for ap in ("AP_R11", "AP_R40"):
                for m in ("bbox", "bev", "3d", "aos"):
                    names |= {f"{key}/{ap}/{m}/{d}" for d in _DIFFS}
        names |= {f"recall/{c}/{t:g}/{n}" for t in IOU_THRESHOLDS for n in ROI_COUNTS}
        names |= {f"part_error/{c}/{a}" for a in ("x", "y", "z", "mean")}
    return names


def flatten_metrics(result: dict) -> dict[str, float]:
    """The numbers of an :func:`evaluate_model` result as ``{name: float}`` (see module doc)."""
    flat: dict[str, float] = {}
    for key, entry in (result.get("kitti") or {}).items():
        for ap in ("AP_R11", "AP_R40"):
            for m, values in entry[ap].items():
                if values is not None:
                    flat.update({f"{key}/{ap}/{m}/{d}": float(v) for d, v in zip(_DIFFS, values)})
    for res in (result.get("lidar") or {}).values():
        levels = res["difficulty"]["levels"]
        for key, entry in res.items():
            if key == "difficulty":
                continue
            for ap in ("AP_R11", "AP_R40"):
                for m, values in entry[ap].items():
                    flat.update({f"{key}/{ap}/{m}/{d}": float(v) for d, v in zip(levels, values)})
    for cls, rec in (result.get("recall") or {}).items():
        for t, per_n in rec["recall"].items():
            flat.update({f"recall/{cls}/{t}/{n}": v for n, v in per_n.items() if v is not None})
    for cls, err in (result.get("part_error") or {}).items():
        flat.update({f"part_error/{cls}/{a}": err[a] for a in ("x", "y", "z", "mean")
                     if err.get(a) is not None})
    return flat


def select_metric(flat: dict[str, float], key: str, classes: list[str]) -> tuple[str, float | None]:
    """``(key, value)`` of the metric that picks best.pt (default: first class 3D R40 moderate)."""
    key = key or f"{classes[0]}/AP_R40/3d/moderate"
    value = flat.get(key)
    return key, (float(value) if value is not None and math.isfinite(value) else None)


def check_metric_name(key: str, classes: list[str]) -> None:
    """Raise ConfigError if ``train.best_metric`` names no metric evaluation can produce."""
    if key and key not in metric_names(classes):
        raise ConfigError(f"train.best_metric: unknown metric {key!r} "
                          f"(e.g. {classes[0]}/AP_R40/3d/moderate, recall/{classes[0]}/0.7/100)")


@torch.no_grad()
def evaluate_model(
    model: nn.Module,
    cfg: Any,
    dataset: Any,
    *,
    out_dir: str | Path | None = None,
    device: torch.device | str | None = None,
    make_loader: Any = None,
    batch_size: int = 1,
    num_workers: int = 0,
    progress: bool = True,
) -> dict:
    """Detections on every frame of ``dataset`` and their metrics (see the module doc).

    Args:
        model: eval-mode forward returns ``list[Detections]`` (one per frame).
        cfg: the run config (``engine.config.Config``).
        dataset: frames with ``annos`` (full KITTI labels) for the KITTI metric, ``calib``
            for result files; frames without them are detected but not scored.
        out_dir: where to write ``data/``, ``kitti_table.txt`` and ``metrics.json`` (None: nowhere).
        make_loader: ``(dataset, cfg, batch_size, num_workers, sampler) -> loader`` of
            ``Batch`` es with ``frames`` kept (default: the KITTI ``make_dataloader``).
    Returns:
        the metrics.json content.
    """
    apply_malloc_policy()  # reuse freed large blocks frame after frame (parta2.machine)
    device = torch.device(device) if device is not None else next(model.parameters()).device
    classes = list(cfg.class_names)
    make_loader = make_loader or default_components().make_loader
    loader = make_loader(dataset, cfg, batch_size, num_workers, None)
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        (out_dir / "data").mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    recall = {c: RecallAccumulator() for c in classes}
    part = {c: PartErrorAccumulator(cfg.model.point_head.part_frame) for c in classes}
    gt_annos, det_annos = [], []
    lidar_gt, lidar_det = [], []
    camera_free = getattr(dataset, "format", "kitti") == "custom"
    scored = True
    n_frames, seconds = 0, 0.0
    bar = tqdm(total=len(dataset), desc="evaluate", disable=not progress, dynamic_ncols=True,
               unit="frame", leave=False)
    governor = ThreadGovernor(enabled=None if device.type == "cpu" else False)
    for batch in loader:
        if batch is None:
            continue
        t0 = time.perf_counter()
        with governor.applied():  # the cores the other processes leave free (CPU)
            dets = model(batch.to(device))
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds += time.perf_counter() - t0
        for frame, det in zip(batch.frames, dets, strict=True):
            det = det.to("cpu")
            n_frames += 1
            if camera_free or isinstance(frame.annos, LidarLabels):
                lidar_det.append(_lidar_result(det, out_dir, frame.frame_id))
                if frame.annos is not None:
                    lidar_gt.append(frame.annos)
                objects = None
            elif frame.calib is not None:
                objects = detections_to_kitti(det, frame.calib, tuple(frame.image_size))
                if out_dir is not None:
                    from parta2.data.kitti import write_label

                    write_label(out_dir / "data" / f"{frame.frame_id}.txt", objects)
            else:
                objects = None
            scored = scored and objects is not None and frame.annos is not None
            if scored:
                gt_annos.append(frame.annos)
                det_annos.append(objects)
            _add_stage_one(recall, part, frame, det)
        bar.update(len(batch.frames))
    bar.close()
    if was_training:
        model.train()

    result: dict = {"split": getattr(dataset, "split", None), "num_frames": n_frames}
    if scored and n_frames:
        from parta2.eval.kitti import evaluate

        result["kitti"] = evaluate(gt_annos, det_annos, classes)
    else:
        result["kitti"] = None
    if lidar_gt and len(lidar_gt) == len(lidar_det):
        from parta2.eval.lidar import evaluate_lidar

        result["lidar"] = {d: evaluate_lidar(lidar_gt, lidar_det, classes, d)
                           for d in ("range", "points")}
    result["recall"] = {c: r.result() for c, r in recall.items() if r.num_gt}
    result["part_error"] = {c: p.result() for c, p in part.items() if p.errors}
    result["seconds_per_frame"] = seconds / n_frames if n_frames else None
    result["flat"] = flatten_metrics(result)
    if out_dir is not None:
        _write_outputs(result, out_dir)
    return result


def evaluate_checkpoint(checkpoint: str | Path, data_root: str | Path, split: str,
                        out_dir: str | Path, *, device: str | None = None,
                        data_overrides: dict | None = None,
                        sparse_gemm: str | None = None) -> dict:
    """:func:`evaluate_model` of a checkpoint's model on ``split`` of a KITTI-layout
    ``data_root``, with the run config's batch size and loader workers (``parta2 evaluate``).

    Args:
        device: default cuda if available, else cpu.
        data_overrides: ``data`` keys that replace the checkpoint config's for reading this
            dataset, e.g. ``{"point_dims": 5, "intensity_max": 255}`` (``--point-dims``,
            ``--intensity-max``).
        sparse_gemm: the sparse convolutions' GEMM precision instead of the checkpoint
            config's (``--sparse-gemm``, :func:`~parta2.engine.build.model_from_checkpoint`).
    Returns:
        the metrics.json content (also written to ``out_dir``).
    """
    import dataclasses

    check_split_inputs(data_root, split, out_dir)
    model, cfg = model_from_checkpoint(checkpoint, device=device, sparse_gemm=sparse_gemm)
    if data_overrides:
        try:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **data_overrides))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"data overrides {data_overrides}: {exc}") from exc
    comps = default_components()
    dataset = comps.build_dataset(cfg, Path(data_root), split, False)
    return evaluate_model(model, cfg, dataset, out_dir=out_dir, make_loader=comps.make_loader,
                          batch_size=cfg.train.batch_size, num_workers=cfg.train.num_workers)


def check_split_inputs(data_root: str | Path, split: str, out_dir: str | Path | None = None,
                       ) -> list[str]:
    """The ids of ``split`` after checking, before any model runs, that it names frames
    and that every frame has its files: ``velodyne/ID.bin``, ``calib/ID.txt`` and, when
    the split has a ``label_2`` folder, ``label_2/ID.txt`` (camera-free layout:
    ``points/ID.npy|.bin`` and, with a ``labels`` folder, ``labels/ID.txt``) (``skip_bad_frames`` skips
    malformed frames, not missing ones). ``out_dir`` must not be a file.

    Raises:
        DataFormatError: no split file, an empty split, ``out_dir`` a file.
        MissingFilesError: the frames without their files (the first few named).
    """
    from parta2.data.custom import custom_split_ids, missing_custom_files, resolve_format
    from parta2.data.kitti.frame import split_dir_and_ids
    from parta2.eval.kitti import MissingFilesError

    root = Path(data_root)
    custom = resolve_format(root, "auto") == "custom"
    if custom:
        data_dir, ids = root, custom_split_ids(root, split)
    else:
        data_dir, ids = split_dir_and_ids(root, split)
    if not ids:
        raise DataFormatError(f"{root / 'ImageSets' / f'{split}.txt'}: split {split!r} names "
                              "no frames")
    if out_dir is not None:
        for p in (Path(out_dir), Path(out_dir) / "data"):
            if p.exists() and not p.is_dir():
                raise DataFormatError(f"--out {out_dir}: {p} is a file, not a folder")
    kinds = [("velodyne", ".bin"), ("calib", ".txt")]
    if (data_dir / "label_2").is_dir():
        kinds.append(("label_2", ".txt"))
    if custom:
        missing = missing_custom_files(root, ids)
    else:
        missing = [data_dir / sub / f"{i}{ext}" for i in ids for sub, ext in kinds
                   if not (data_dir / sub / f"{i}{ext}").is_file()]
    if missing:
        frames = {p.stem for p in missing}
        shown = ", ".join(str(p) for p in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise MissingFilesError(f"split {split!r}: {len(frames)} of {len(ids)} frames lack "
                                f"their files: {shown}{more}")
    return ids


def _lidar_result(det: Detections, out_dir: Path | None, frame_id: str) -> LidarLabels:
    """One frame's detections as camera-free result lines (written to ``out_dir/data``)."""
    boxes = det.boxes.detach().double().numpy().reshape(-1, 7)
    names = np.array(det.label_names, dtype="<U64").reshape(-1)
    scores = det.scores.detach().double().numpy().reshape(-1)
    if out_dir is not None:
        write_lidar_label(out_dir / "data" / f"{frame_id}.txt", boxes, names, scores)
    return LidarLabels(boxes, names, scores)


def _add_stage_one(recall: dict, part: dict, frame, det: Detections) -> None:
    """Feed one frame's proposals and point outputs to the per-class accumulators."""
    names = np.asarray(frame.gt_names)
    diff = torch.as_tensor(np.asarray(frame.difficulty, dtype=np.int64))
    boxes = torch.as_tensor(np.asarray(frame.gt_boxes, dtype=np.float32)).reshape(-1, 7)
    for cls in recall:
        mask = torch.as_tensor(names == cls) if len(names) else torch.zeros(0, dtype=torch.bool)
        if det.proposals is not None:
            moderate = mask & (diff >= 0) & (diff <= 1)
            recall[cls].add(det.proposals, boxes[moderate], scores=det.proposal_scores)
        locs = det.point_part_locs  # (P, 3); a model without part supervision may give (P, 0)
        if locs is not None and det.point_coords is not None and locs.shape[-1] == 3:
            part[cls].add(det.point_coords, locs, boxes[mask], diff[mask])


def _write_outputs(result: dict, out_dir: Path) -> None:
    from parta2.eval.kitti import format_table

    if result["kitti"] is not None:
        (out_dir / "kitti_table.txt").write_text(format_table(result["kitti"]) + "\n")
    if result.get("lidar"):
        from parta2.eval.lidar import format_lidar_table

        (out_dir / "lidar_table.txt").write_text(
            "\n\n".join(format_lidar_table(r) for r in result["lidar"].values()) + "\n")
    tmp = out_dir / "metrics.json.tmp"
    tmp.write_text(json.dumps(result, indent=2, allow_nan=True))
    tmp.replace(out_dir / "metrics.json")


def summary_lines(result: dict) -> list[str]:
    """Human-readable lines: the KITTI table, recall at 100 RoIs, part error."""
    from parta2.eval.kitti import format_table

    lines = []
    if result.get("kitti"):
        lines.append(format_table(result["kitti"]))
    if result.get("lidar"):
        from parta2.eval.lidar import format_lidar_table

        lines += [format_lidar_table(r) for r in result["lidar"].values()]
    for cls, rec in (result.get("recall") or {}).items():
        r = rec["recall"]
        row = ", ".join(f"IoU {t}: " + " ".join(f"{n}:{v:.1f}" for n, v in per.items()
                                                if v is not None) for t, per in r.items())
        lines.append(f"{cls} proposal recall (moderate, % by #RoIs; mean "
                     f"{rec['mean_proposals']:.0f} proposals/frame) {row}")
    for cls, err in (result.get("part_error") or {}).items():
        if err["mean"] is not None:
            lines.append(f"{cls} part-location error over {err['num_objects']} objects: "
                         f"x {err['x']:.4f} y {err['y']:.4f} z {err['z']:.4f} "
                         f"mean {err['mean']:.4f}")
    if result.get("seconds_per_frame") is not None:
        lines.append(f"{result['num_frames']} frames, {result['seconds_per_frame']:.3f} s/frame "
                     "(model forward)")
    return lines
