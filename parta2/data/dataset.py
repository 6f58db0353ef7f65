"""KITTI-layout dataset -> :class:`~parta2.structures.Frame` s, and its DataLoader.

A sample (``KittiDataset[i]``), steps 1-3 in ``parta2.data.kitti.frame.load_raw_frame``
(the file boundary):

1. read ``velodyne``, ``calib``, ``label_2`` (absent for ``testing``), the
   image size (``image_2`` PNG header, else 1242 x 375);
2. convert the target-class labels camera -> LiDAR **once**
   (``objects_to_lidar_boxes``); classes not in ``classes``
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
from parta2.data.layouts import FrameSource
from parta2.data.pipeline import box_owner, collate, crop_frame
from parta2.errors import DataFormatError
from parta2.structures import Batch, Frame

__all__ = [
    "KittiDataset",
    "FrameCollator",
    "EpochShuffleSampler",
    "make_dataloader",
]


class KittiDataset(Dataset):
    """A KITTI-layout split as :class:`~parta2.structures.Frame` s (see the module doc).

    Either layout (``cfg.format``, ``parta2.data.layouts.FrameSource``): KITTI, or the
    camera-free one (``parta2.data.custom``: ``points/``, ``labels/``, ``ImageSets/``), whose
    frames have no calibration and whose ``annos`` are ``LidarLabels``.

    Args:
        root: dataset root (``training/``, ``testing/``, ``ImageSets/``; or ``points/``,
            ``labels/``, ``ImageSets/``).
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
        self.source = FrameSource.open(self.root, split, self.cfg, self.classes)
        self.format = self.source.format
        self.data_dir, self.frame_ids = self.source.data_dir, self.source.frame_ids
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
        return self.source.load(index, point_cloud_range=self.cfg.point_cloud_range,
                                count_points=not self.training)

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
