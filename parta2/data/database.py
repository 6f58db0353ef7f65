"""Ground-truth sampling database: build it once (``parta2 prepare``), sample from it in training.

On disk, in ``ROOT/gt_database/`` (written atomically, no pickle):

* ``{split}_points.bin`` — every object's points packed one after the other,
  little-endian float32 (P, 4) ``x, y, z, intensity`` in the **box frame**:
  ``R(-heading) (p - centre)`` metres (not normalised), intensity unchanged.
* ``{split}_index.json`` — ``{"version", "split", "classes", "num_frames",
  "objects": [...]}``, one entry per object: ``name``, ``frame_id``, ``box``
  (the LiDAR box (7,) in its source frame), ``num_points``, ``offset`` (first
  row in the points file), ``difficulty``, ``occluded``, ``truncated``.

Building reads one frame at a time and appends to the points file, so memory
is bounded by one frame. Sampling memory-maps the points file (shared
between DataLoader workers by the OS page cache). Building writes
``{name}.<pid>.tmp`` temporaries and renames them at the end; a failed build
removes its own, and a build first removes those a killed one left (their pid
not running, or the older pid-less ``{name}.tmp``), naming the bytes freed in
its summary.

:class:`GTSampler` pastes objects where they were in their source scene
(their LiDAR box; KITTI frames share the sensor pose relative to the road, as
OpenPCDet assumes) after a BEV collision check, and keeps their z (the bottom
stood on the source frame's ground) unless ``SamplerConfig.ground == "scene"``.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from parta2.data.config import DEFAULT_CLASSES, DataConfig, SamplerConfig
from parta2.data.layouts import FrameSource
from parta2.data.pipeline import box_owner
from parta2.data.pointcloud_io import intensity_rule
from parta2.errors import DataFormatError
from parta2.geometry import box_frame_to_points, points_in_boxes_pairs, points_to_box_frame
from parta2.structures import Frame

__all__ = ["build_database", "database_paths", "GTSampler", "box_frame_to_lidar"]

DB_VERSION = 1
GROUND_RING_M = 2.0
"""Width (m) of the BEV ring around a pasted box whose scene points estimate the ground."""
GROUND_PERCENTILE = 10.0
"""Percentile of the ring points' z taken as the ground height (robust to cars/walls)."""
GROUND_MIN_POINTS = 10
"""Fewer ring points than this: keep the box z."""


def database_paths(db_dir: str | Path, split: str = "train") -> tuple[Path, Path]:
    """(points file, index file) of a split's database in ``db_dir``."""
    db_dir = Path(db_dir)
    return db_dir / f"{split}_points.bin", db_dir / f"{split}_index.json"


def lidar_to_box_frame(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(N, 4) LiDAR points -> box frame ``R(-heading)(p - centre)`` (intensity kept), in float64."""
    out = points.astype(np.float64, copy=True)
    out[:, :3] = points_to_box_frame(out, np.asarray(box, dtype=np.float64))
    return out.astype(np.float32)


def box_frame_to_lidar(
    local: np.ndarray, boxes: np.ndarray, box_of_point: np.ndarray
) -> np.ndarray:
    """Inverse of :func:`lidar_to_box_frame`, vectorised over many boxes.

    Args:
        local: (N, 4) box-frame points; boxes: (S, 7) LiDAR boxes;
        box_of_point: (N,) int index into ``boxes`` of each point.
    Returns:
        (N, 4) float32 LiDAR points.
    """
    out = local.astype(np.float64, copy=True)
    out[:, :3] = box_frame_to_points(out, boxes.astype(np.float64), box_of_point)
    return out.astype(np.float32)


# --------------------------------------------------------------------------- build

_TEMP = re.compile(r"^[\w.-]+_(?:points\.bin|index\.json)(?:\.(\d+))?\.tmp$")
"""Temporaries of :func:`build_database`: ``{split}_points.bin.<pid>.tmp`` (no pid: older)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, not ours
        return True
    return True


def clean_stale_temporaries(db_dir: str | Path) -> tuple[int, int]:
    """Remove the temporaries a killed :func:`build_database` left in ``db_dir`` (those
    whose writer's pid is not running, or pid-less old names); ``(files, bytes)`` removed."""
    files = size = 0
    db_dir = Path(db_dir)
    if not db_dir.is_dir():
        return 0, 0
    for path in db_dir.iterdir():
        m = _TEMP.match(path.name)
        if not m or not path.is_file():
            continue
        pid = int(m.group(1)) if m.group(1) else None
        if pid is not None and (pid == os.getpid() or _pid_alive(pid)):
            continue  # a live build's file
        try:
            n = path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            continue
        files, size = files + 1, size + n
    return files, size


def _format_bytes(n: int) -> str:
    return f"{n} bytes" if n < 1024 else (
        f"{n / 1024:.1f} KB" if n < 1 << 20 else f"{n / (1 << 20):.1f} MB")


def _pairs(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point index, box index) of every point inside every box, sorted by box then point.

    The same float32 membership as ``box_owner``.
    """
    pt_idx, box_idx = points_in_boxes_pairs(
        torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float32)),
        torch.from_numpy(np.asarray(boxes, dtype=np.float32)))
    pt_idx, box_idx = pt_idx.numpy(), box_idx.numpy()
    order = np.lexsort((pt_idx, box_idx))
    return pt_idx[order], box_idx[order]


def build_database(
    root: Path,
    split: str = "train",
    classes: Sequence[str] | None = None,
    progress: bool = True,
    skip_bad_frames: bool = False,
    cfg: DataConfig | None = None,
) -> str:
    """Extract every labelled object of ``classes`` in ``split`` into ``ROOT/gt_database``.

    Objects are taken from the raw point cloud (no FOV/range crop); an object's
    points are those ``parta2.geometry.points_in_boxes`` assigns to its box.

    Args:
        root: KITTI-layout dataset root.
        split: ``ImageSets/{split}.txt`` (frames read from ``training/``).
        classes: object types to store (default Car, Pedestrian, Cyclist).
        progress: show a tqdm progress bar.
        skip_bad_frames: warn and skip a malformed frame instead of raising.
        cfg: the data config: the layout (``format``), ``point_dims``, ``intensity_max``,
            ``ignore_classes`` (default ``DataConfig()``; its ``classes`` are not used).
    Returns:
        A one-line summary (objects per class, frames, where; for the camera-free layout
        or an intensity rule other than KITTI's, the layout and the rule).
    Raises:
        DataFormatError: a malformed frame (named), unless ``skip_bad_frames``.
    """
    root = Path(root)
    classes = list(classes) if classes else list(DEFAULT_CLASSES)
    cfg = cfg if cfg is not None else DataConfig(fov_crop=False)
    if cfg.fov_crop:  # the database takes objects from the whole cloud, either layout
        import dataclasses

        cfg = dataclasses.replace(cfg, fov_crop=False)
    source = FrameSource.open(root, split, cfg, classes)
    ids = source.frame_ids
    db_dir = root / "gt_database"
    db_dir.mkdir(parents=True, exist_ok=True)
    stale_files, stale_bytes = clean_stale_temporaries(db_dir)
    points_path, index_path = database_paths(db_dir, split)
    tmp_points = points_path.with_name(f"{points_path.name}.{os.getpid()}.tmp")
    tmp_index = index_path.with_name(f"{index_path.name}.{os.getpid()}.tmp")
    try:
        objects, offset, skipped = _extract(source, progress, skip_bad_frames, tmp_points)
        index = {
            "version": DB_VERSION,
            "split": split,
            "classes": classes,
            "num_frames": len(ids) - skipped,
            "objects": objects,
        }
        tmp_index.write_text(json.dumps(index))
        os.replace(tmp_points, points_path)
        os.replace(tmp_index, index_path)
    except BaseException:
        for tmp in (tmp_points, tmp_index):
            tmp.unlink(missing_ok=True)
        raise
    per_class = {c: sum(o["name"] == c for o in objects) for c in classes}
    listed = ", ".join(f"{c} {n}" for c, n in per_class.items())
    extra = f", {skipped} bad frames skipped" if skipped else ""
    stale = (f"; removed {stale_files} stale temporary file(s) of an interrupted prepare "
             f"({_format_bytes(stale_bytes)})") if stale_files else ""
    layout = ""
    if source.format == "custom" or cfg.intensity_max != 1 or cfg.point_dims is not None:
        dims = (f"data.point_dims {cfg.point_dims}" if cfg.point_dims
                else "data.point_dims not set: 4 values per .bin point")
        layout = f" [{source.format} layout; {dims}; {intensity_rule(cfg.intensity_max)}]"
    return (
        f"gt database: {len(objects)} objects ({listed}) from {len(ids) - skipped} {split} "
        f"frames{extra}, {offset} points -> {db_dir}{stale}{layout}"
    )


def _extract(source: FrameSource, progress, skip_bad_frames, tmp_points
             ) -> tuple[list[dict], int, int]:
    """Write every object's box-frame points to ``tmp_points``; (index entries, points, skipped)."""
    iterator = range(len(source.frame_ids))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"gt database ({source.split})", unit="frame")
    objects: list[dict] = []
    offset = 0
    skipped = 0
    with open(tmp_points, "wb") as out:
        for index in iterator:
            frame_id = source.frame_ids[index]
            try:
                frame, _ = source.load(index, fov_crop=False, count_points=False)
            except DataFormatError as exc:
                if not skip_bad_frames:
                    raise
                warnings.warn(f"skipping bad frame {frame_id}: {exc}", stacklevel=3)
                skipped += 1
                continue
            if len(frame.gt_boxes) == 0:
                continue
            # every (point, box) pair: a point inside two overlapping labels goes to both
            pt_idx, box_idx = _pairs(frame.points, frame.gt_boxes)
            counts = np.bincount(box_idx, minlength=len(frame.gt_boxes))
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            for m in range(len(frame.gt_boxes)):
                pts = frame.points[pt_idx[starts[m]: starts[m] + counts[m]]]
                local = lidar_to_box_frame(pts, frame.gt_boxes[m])
                out.write(np.ascontiguousarray(local, dtype="<f4").tobytes())
                objects.append({
                    "name": str(frame.gt_names[m]),
                    "frame_id": frame_id,
                    "box": [float(v) for v in frame.gt_boxes[m]],
                    "num_points": int(counts[m]),
                    "offset": offset,
                    "difficulty": int(frame.difficulty[m]),
                    "occluded": int(frame.occlusion[m]),
                    "truncated": float(frame.truncation[m]),
                })
                offset += int(counts[m])
    return objects, offset, skipped


# --------------------------------------------------------------------------- sample


class GTSampler:
    """Copy-paste augmentation from a database built by :func:`build_database`.

    ``sample`` per class c draws (without replacement, from the frame's RNG) up
    to ``sample_groups[c] - n_c`` database objects (n_c: boxes of c already in
    the frame) among those with ``>= min_points`` points and a difficulty not in
    ``filter_difficulty``; rejects a candidate whose BEV box overlaps
    (``iou_bev > 0``) an existing box, an obstacle box, an object accepted for
    an earlier class or an earlier candidate of its own class; moves the
    accepted ones to the ground (``cfg.ground``); removes the scene points
    inside them; and prepends their points (restored to the LiDAR frame).
    """

    def __init__(self, db_dir: str | Path, cfg: SamplerConfig, classes: Sequence[str],
                 split: str | None = None):
        self.cfg = cfg
        self.classes = list(classes)
        split = split or cfg.database_split
        points_path, index_path = database_paths(db_dir, split)
        if not index_path.is_file() or not points_path.is_file():
            raise DataFormatError(
                f"GT sampling database not found in {db_dir} (split {split}): run "
                f"`parta2 prepare --data ROOT` first, or set data.sampler.enabled=false"
            )
        try:
            index = json.loads(index_path.read_text())
            objs = index["objects"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise DataFormatError(f"{index_path}: not a parta2 GT database index ({exc})") from exc
        n_rows = points_path.stat().st_size // 16
        self._points = (
            np.memmap(points_path, dtype="<f4", mode="r", shape=(n_rows, 4))
            if n_rows else np.zeros((0, 4), np.float32)
        )
        self._points_path = points_path
        names = np.array([o["name"] for o in objs], dtype="<U32")
        num_points = np.array([o["num_points"] for o in objs], dtype=np.int64)
        difficulty = np.array([o["difficulty"] for o in objs], dtype=np.int64)
        self.boxes = np.array([o["box"] for o in objs], dtype=np.float32).reshape(-1, 7)
        self.num_points = num_points
        self.offsets = np.array([o["offset"] for o in objs], dtype=np.int64)
        self.difficulty = difficulty
        self.occluded = np.array([o.get("occluded", 0) for o in objs], dtype=np.int64)
        self.truncated = np.array([o.get("truncated", 0.0) for o in objs], dtype=np.float32)
        self.names = names
        if len(objs) and int((self.offsets + num_points).max()) > n_rows:
            raise DataFormatError(f"{points_path}: shorter than its index says (rebuild it)")
        usable = (num_points >= cfg.min_points) & ~np.isin(difficulty, cfg.filter_difficulty)
        # classes of sample_groups that are not targets are never pasted
        self.targets = {c: int(n) for c, n in cfg.sample_groups.items() if c in self.classes}
        self.pools = {c: np.flatnonzero(usable & (names == c)) for c in self.targets}

    @classmethod
    def from_root(cls, root: str | Path, cfg: SamplerConfig, classes: Sequence[str]) -> GTSampler:
        """The sampler of dataset ``root`` (``cfg.database`` relative to it unless absolute)."""
        db = Path(cfg.database)
        return cls(db if db.is_absolute() else Path(root) / db, cfg, classes)

    def __getstate__(self):  # memmaps re-open in the worker instead of being pickled
        state = self.__dict__.copy()
        state["_points"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        n_rows = self._points_path.stat().st_size // 16
        self._points = (np.memmap(self._points_path, dtype="<f4", mode="r", shape=(n_rows, 4))
                        if n_rows else np.zeros((0, 4), np.float32))

    def pool_sizes(self) -> dict[str, int]:
        """Usable database objects per class."""
        return {c: len(p) for c, p in self.pools.items()}

    def object_points(self, entry: int) -> np.ndarray:
        """(n, 4) box-frame points of database object ``entry``."""
        o, n = self.offsets[entry], self.num_points[entry]
        return np.asarray(self._points[o: o + n], dtype=np.float32)

    # ------------------------------------------------------------------ sampling

    def _choose(self, frame: Frame, obstacles: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Database entries to paste (collision-free), class by class."""
        from parta2.geometry import iou_bev

        draws, cls_of = [], []
        for k, (name, target) in enumerate(self.targets.items()):
            pool = self.pools[name]
            want = min(target - int(np.sum(frame.gt_names == name)), len(pool))
            if want > 0:
                draws.append(pool[rng.choice(len(pool), size=want, replace=False)])
                cls_of.append(np.full(want, k))
        if not draws:
            return np.zeros(0, np.int64)
        cand = np.concatenate(draws)  # (S,) candidates, grouped by class in config order
        cls_of = np.concatenate(cls_of)
        taken = np.concatenate([np.asarray(frame.gt_boxes, np.float32).reshape(-1, 7),
                                np.asarray(obstacles, np.float32).reshape(-1, 7)])
        cboxes = self.boxes[cand]
        # one pairwise BEV IoU: candidates x (candidates, existing + obstacles)
        hits = (iou_bev(torch.from_numpy(cboxes),
                        torch.from_numpy(np.concatenate([cboxes, taken]))) > 0).numpy()
        s = len(cand)
        bad = hits[:, s:].any(axis=1)  # (S,) overlaps the scene's boxes or obstacles
        cc = hits[:, :s]  # (S, S) candidate overlaps
        earlier = np.tri(s, k=-1, dtype=bool)  # j < i
        same = cls_of[:, None] == cls_of[None, :]
        # within a class an earlier candidate wins over a later one (drawn or not)
        bad |= (cc & earlier & same).any(axis=1)
        accepted = np.zeros(s, dtype=bool)
        for k in np.unique(cls_of):  # a class must avoid the objects accepted before it
            mine = cls_of == k
            ok = mine & ~bad & ~(cc & accepted[None, :]).any(axis=1)
            accepted |= ok
        return cand[accepted]

    def _ground_shift(self, boxes: np.ndarray, scene: np.ndarray) -> np.ndarray:
        """(S,) z shift putting each box bottom on the local ground of ``scene`` points."""
        half_diag = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])  # (S,)
        d = np.hypot(scene[None, :, 0] - boxes[:, None, 0], scene[None, :, 1] - boxes[:, None, 1])
        ring = (d > half_diag[:, None]) & (d < half_diag[:, None] + GROUND_RING_M)  # (S, N)
        z = np.where(ring, scene[None, :, 2], np.nan)
        enough = ring.sum(axis=1) >= GROUND_MIN_POINTS
        shift = np.zeros(len(boxes), np.float32)
        if enough.any():
            ground = np.nanpercentile(z[enough], GROUND_PERCENTILE, axis=1)
            bottom = boxes[enough, 2] - boxes[enough, 5] / 2
            shift[enough] = ground - bottom
        return shift

    def sample(self, frame: Frame, rng: np.random.Generator,
               obstacles: np.ndarray | None = None) -> Frame:
        """Paste database objects into ``frame`` (a new Frame; ``frame`` is unchanged).

        Args:
            frame: LiDAR frame with its target GT boxes.
            rng: the sample's generator (every draw comes from it).
            obstacles: (K, 7) further LiDAR boxes nothing may be pasted onto
                (the frame's non-target objects: Van, Truck, Person_sitting, ...).
        Returns:
            The frame with the pasted objects appended to the GT arrays
            (``num_points_in_gt`` from the database) and their points prepended.
        """
        obstacles = np.zeros((0, 7), np.float32) if obstacles is None else obstacles
        entries = self._choose(frame, obstacles, rng)
        if len(entries) == 0:
            return frame
        boxes = self.boxes[entries].copy()  # (S, 7)
        if self.cfg.ground == "scene":
            boxes[:, 2] += self._ground_shift(boxes, frame.points)
        local = [self.object_points(e) for e in entries]
        owner = np.repeat(np.arange(len(entries)), [len(p) for p in local])
        obj_points = box_frame_to_lidar(np.concatenate(local), boxes, owner)
        scene = frame.points
        if self.cfg.remove_overlapping_points and len(scene):
            scene = scene[box_owner(scene, boxes) < 0]
        labels = np.array([self.classes.index(n) + 1 for n in self.names[entries]], np.int64)
        return Frame(
            frame_id=frame.frame_id,
            points=np.concatenate([obj_points, scene]).astype(np.float32),
            gt_boxes=np.concatenate([frame.gt_boxes, boxes]).astype(np.float32),
            gt_names=np.concatenate([frame.gt_names.astype("<U32"), self.names[entries]]),
            gt_labels=np.concatenate([frame.gt_labels, labels]),
            difficulty=np.concatenate([frame.difficulty, self.difficulty[entries]]),
            occlusion=np.concatenate([frame.occlusion, self.occluded[entries]]),
            truncation=np.concatenate([frame.truncation, self.truncated[entries]]),
            num_points_in_gt=np.concatenate([frame.num_points_in_gt, self.num_points[entries]]),
            calib=frame.calib,
            image_size=frame.image_size,
            annos=frame.annos,
        )
