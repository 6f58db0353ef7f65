"""KITTI-layout dataset -> :class:`~parta2.structures.Frame` s, and its DataLoader.

A sample (``KittiDataset[i]``):

1. read ``velodyne``, ``calib``, ``label_2`` (absent for ``testing``), the
   image size (``image_2`` PNG header, else 1242 x 375);
2. convert the target-class labels camera -> LiDAR **once**
   (``parta2.geometry.boxes_camera_to_lidar``); classes not in ``classes``
   (Van, Truck, Person_sitting, Tram, Misc) are dropped from the targets as
   OpenPCDet does (their points stay, as background; in GT sampling their boxes
   are obstacles nothing is pasted onto); DontCare is dropped too. The full
   label list (camera frame, every type) is kept in ``Frame.annos`` for
   evaluation;
3. camera-FOV crop (``cfg.fov_crop``);
4. training only: GT sampling, flip, rotation, scaling — every random draw from
   ``numpy.random.default_rng([cfg.seed, epoch, index])``, so a sample depends
   only on (seed, epoch, index), whatever the worker or the order;
5. range crop (and in training, GT boxes whose centre left the range are dropped),
   point shuffle (training), ``num_points_in_gt`` counted.

Bad data raises :class:`~parta2.errors.DataFormatError` naming the frame:
a corrupt ``.bin`` or one with NaN/inf values, a label that fails to parse, a
missing calib, a labelled (non-DontCare) box of zero or negative size, no point
inside the range (after the FOV crop). With ``cfg.skip_bad_frames`` a warning
is issued instead and the frame is skipped: in training the next good index
is returned in its place, at test ``None`` (``collate`` drops it; a batch of
only bad frames collates to ``None`` in :func:`make_dataloader`).
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from parta2.data.augment import augment_frame
from parta2.data.config import DataConfig
from parta2.data.database import GTSampler
from parta2.data.kitti.calibration import read_calib
from parta2.data.kitti.io import image_size, read_label, read_split, read_velodyne
from parta2.data.pipeline import box_owner, collate, crop_frame, fov_mask, range_mask
from parta2.errors import DataFormatError
from parta2.structures import Batch, Frame

__all__ = [
    "KittiDataset",
    "FrameCollator",
    "EpochShuffleSampler",
    "make_dataloader",
    "load_raw_frame",
    "split_dir_and_ids",
    "kitti_difficulty",
]

# KITTI difficulty (shared/specs/kitti-eval.md §2; the devkit ignores height <= MIN_HEIGHT)
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)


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


def _boxes_to_lidar(objects, calib) -> np.ndarray:
    """KittiObjects -> (M, 7) float32 LiDAR boxes."""
    from parta2.geometry import boxes_camera_to_lidar

    if not objects:
        return np.zeros((0, 7), np.float32)
    cam = np.array([[*o.location, o.dimensions[2], o.dimensions[0], o.dimensions[1],
                     o.rotation_y] for o in objects], dtype=np.float64)  # x y z l h w ry
    return boxes_camera_to_lidar(torch.from_numpy(cam), calib).numpy().astype(np.float32)


def load_raw_frame(
    data_dir: Path, frame_id: str, classes: Sequence[str], fov_crop: bool = True,
    point_cloud_range: Sequence[float] | None = None,
) -> tuple[Frame, np.ndarray]:
    """Read one frame (steps 1-3 of the module doc).

    Args:
        data_dir: ``ROOT/training`` or ``ROOT/testing``.
        classes: target classes (label k = ``classes[k-1]``).
        fov_crop: drop points outside the camera FOV.
        point_cloud_range: if given, a frame with no point inside it is an error.
    Returns:
        ``(frame, obstacles)``: the Frame (``num_points_in_gt`` -1) and the (K, 7)
        LiDAR boxes of the non-target, non-DontCare labelled objects.
    Raises:
        DataFormatError: naming the frame.
    """
    data_dir = Path(data_dir)
    where = f"frame {frame_id} ({data_dir})"
    try:
        points = read_velodyne(data_dir / "velodyne" / f"{frame_id}.bin")
        calib = read_calib(data_dir / "calib" / f"{frame_id}.txt")
        size = image_size(data_dir, frame_id)
        label_path = data_dir / "label_2" / f"{frame_id}.txt"
        annos = read_label(label_path) if label_path.parent.is_dir() else None
    except DataFormatError as exc:
        raise DataFormatError(f"{where}: {exc}") from exc
    except FileNotFoundError as exc:
        raise DataFormatError(f"{where}: missing file {exc.filename}") from exc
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
        gt_boxes=_boxes_to_lidar(targets, calib),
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
    return frame, _boxes_to_lidar(others, calib)


class KittiDataset(Dataset):
    """A KITTI-layout split as :class:`~parta2.structures.Frame` s (see the module doc).

    Args:
        root: dataset root (``training/``, ``testing/``, ``ImageSets/``).
        split: ``train``, ``val``, ``test`` or any ``ImageSets/{split}.txt``.
        classes: target classes (default ``cfg.classes``).
        cfg: the data config (default ``DataConfig()``).
        training: augment (and GT-sample if ``cfg.sampler.enabled``; needs
            ``parta2 prepare``), training voxel cap, GT range filter.
    """

    def __init__(self, root: str | Path, split: str = "train", classes: Sequence[str] | None = None,
                 cfg: DataConfig | None = None, training: bool = False):
        self.root = Path(root)
        self.split = split
        self.cfg = cfg if cfg is not None else DataConfig()
        self.classes = list(classes) if classes is not None else list(self.cfg.classes)
        self.training = training
        self.data_dir, self.frame_ids = split_dir_and_ids(self.root, split)
        self.sampler = (GTSampler.from_root(self.root, self.cfg.sampler, self.classes)
                        if training and self.cfg.sampler.enabled else None)
        # shared memory: DataLoader workers (also persistent ones) see set_epoch()
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def epoch(self) -> int:
        return int(self._epoch[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (call before iterating it)."""
        self._epoch[0] = int(epoch)

    def sample_rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        """The numpy generator of sample ``index`` in ``epoch`` (default: the current one)."""
        epoch = self.epoch if epoch is None else epoch
        return np.random.default_rng([int(self.cfg.seed), int(epoch), int(index)])

    def load_frame(self, index: int) -> Frame:
        """The un-augmented, FOV-cropped frame ``index`` (no range crop)."""
        return self._load(index)[0]

    def _load(self, index: int) -> tuple[Frame, np.ndarray]:
        return load_raw_frame(self.data_dir, self.frame_ids[index], self.classes,
                              self.cfg.fov_crop, self.cfg.point_cloud_range)

    def get_frame(self, index: int) -> Frame:
        """Sample ``index`` (raises DataFormatError on bad data, whatever skip_bad_frames)."""
        frame, obstacles = self._load(index)
        rng = self.sample_rng(index) if self.training else None
        if self.training:
            if self.sampler is not None:
                frame = self.sampler.sample(frame, rng, obstacles)
            frame = augment_frame(frame, self.cfg.augment, rng)
        frame = crop_frame(frame, self.cfg, self.training)
        if self.training and self.cfg.augment.enabled and self.cfg.augment.shuffle_points:
            frame.points = frame.points[rng.permutation(len(frame.points))]
        owner = box_owner(frame.points, frame.gt_boxes)
        frame.num_points_in_gt = np.bincount(owner[owner >= 0], minlength=len(frame.gt_boxes))
        if self.training and self.cfg.min_points_in_gt > 0:
            frame = frame.select_boxes(frame.num_points_in_gt >= self.cfg.min_points_in_gt)
        return frame

    def __getitem__(self, index: int) -> Frame | None:
        if not self.cfg.skip_bad_frames:
            return self.get_frame(index)
        n = len(self)
        for step in range(n if self.training else 1):
            i = (index + step) % n
            if i in self._bad:
                continue
            try:
                return self.get_frame(i)
            except DataFormatError as exc:
                self._bad.add(i)
                warnings.warn(f"skipping bad frame {self.frame_ids[i]}: {exc}", stacklevel=2)
        if self.training:
            raise DataFormatError(f"{self.root} split {self.split}: every frame is bad")
        return None


class FrameCollator:
    """``collate_fn`` for :class:`KittiDataset`: frames -> :class:`Batch` (or None if all bad).

    In training the voxel subset (over the cap) is drawn with a torch generator
    seeded from ``(cfg.seed, epoch, frame ids of the batch)``: reproducible and
    independent of the worker that collates.
    """

    def __init__(self, cfg: DataConfig, training: bool, dataset: KittiDataset | None = None):
        self.cfg = cfg
        self.training = training
        self.dataset = dataset

    def __call__(self, frames: Sequence[Frame | None]) -> Batch | None:
        frames = [f for f in frames if f is not None]
        if not frames:
            return None
        generator = None
        if self.training:
            epoch = self.dataset.epoch if self.dataset is not None else 0
            ids = zlib.crc32(",".join(f.frame_id for f in frames).encode())
            seed = np.random.SeedSequence([int(self.cfg.seed), epoch, ids]).generate_state(1)[0]
            generator = torch.Generator().manual_seed(int(seed))
        return collate(frames, self.cfg, self.training, generator)


class EpochShuffleSampler(Sampler):
    """A random order per epoch that depends only on ``(seed, dataset.epoch)``.

    Unlike ``shuffle=True`` (whose torch generator also feeds the worker seeds, so the
    order of later epochs changes with ``num_workers`` and ``persistent_workers``),
    epoch e of a run is the same permutation whatever the loader setup or a resume.
    """

    def __init__(self, dataset: KittiDataset, seed: int = 0):
        self.dataset = dataset
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):
        state = np.random.SeedSequence([self.seed, self.dataset.epoch]).generate_state(1)[0]
        generator = torch.Generator().manual_seed(int(state))
        return iter(torch.randperm(len(self.dataset), generator=generator).tolist())


def _worker_init(worker_id: int) -> None:
    # two cores shared by every worker: one intra-op thread each
    torch.set_num_threads(1)


def make_dataloader(dataset: KittiDataset, cfg: DataConfig, batch_size: int, shuffle: bool,
                    num_workers: int = 0, seed: int = 0, sampler=None) -> DataLoader:
    """A DataLoader of :class:`Batch` es over ``dataset``.

    Args:
        shuffle: random order from :class:`EpochShuffleSampler` (``seed`` and the
            dataset's epoch); ignored when ``sampler`` is given (e.g. a ``DistributedSampler``).
        num_workers: worker processes (persistent; each uses one torch thread).
        sampler: optional index sampler.
    Yields:
        ``Batch`` (or ``None`` for a test batch whose frames were all skipped as bad).
    Call ``dataset.set_epoch(e)`` before each epoch: it selects the order and the
    augmentations, and reaches persistent workers.
    """
    if sampler is None and shuffle:
        sampler = EpochShuffleSampler(dataset, seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=FrameCollator(cfg, dataset.training, dataset),
        worker_init_fn=_worker_init if num_workers > 0 else None,
        persistent_workers=num_workers > 0,
        drop_last=False,
    )
