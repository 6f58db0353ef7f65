"""Typed configuration of the data path (DESIGN.md §4 defaults).

``DataConfig`` is the ``data:`` section of a run config; build it from YAML
with ``parta2.config.from_dict(DataConfig, data["data"])`` — unknown keys
are errors. Every default is the paper's value, or OpenPCDet's
(``kitti_dataset.yaml`` / ``PartA2.yaml``) where the paper is silent.

Voxel grid of the defaults: range x [0, 70.4], y [-40, 40], z [-3, 1] m at
0.05 x 0.05 x 0.1 m -> (D, H, W) = (nz, ny, nx) = (40, 1600, 1408).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["AugmentConfig", "SamplerConfig", "DataConfig", "DEFAULT_CLASSES"]

DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")


@dataclass
class AugmentConfig:
    """Training-time global augmentations (applied after GT sampling, in this order).

    Attributes:
        enabled: master switch (False: no flip, rotation, scaling nor point shuffle).
        flip: random flip about the x axis (y -> -y, heading -> -heading).
        flip_prob: probability of the flip per sample.
        rotation: global rotation about +z (points and boxes).
        rotation_range: (lo, hi) radians, uniform; paper U[-pi/4, pi/4].
        scaling: global scaling of xyz and box sizes.
        scaling_range: (lo, hi) factor, uniform; paper U[0.95, 1.05].
        shuffle_points: shuffle the point order of each training frame
            (OpenPCDet does); matters because a voxel averages its first
            ``max_points_per_voxel`` points in point order.
    """

    enabled: bool = True
    flip: bool = True
    flip_prob: float = 0.5
    rotation: bool = True
    rotation_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)
    scaling: bool = True
    scaling_range: tuple[float, float] = (0.95, 1.05)
    shuffle_points: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {self.flip_prob}")
        if self.rotation_range[0] > self.rotation_range[1]:
            raise ValueError(f"rotation_range must be (lo, hi), got {self.rotation_range}")
        lo, hi = self.scaling_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"scaling_range must be 0 < lo <= hi, got {self.scaling_range}")


def _default_sample_groups() -> dict[str, int]:
    return {"Car": 20, "Pedestrian": 15, "Cyclist": 15}


@dataclass
class SamplerConfig:
    """Ground-truth sampling (copy-paste of database objects into a training scene).

    Attributes:
        enabled: use GT sampling in training (needs ``parta2 prepare`` first).
        sample_groups: per class, the *target* number of objects of that class
            in the scene; a scene with n of them already gets up to
            ``target - n`` pasted (OpenPCDet's ``LIMIT_WHOLE_SCENE``). A value, not a
            section: a mapping given (YAML or ``--set data.sampler.sample_groups.Car=15``)
            replaces the whole default, so list every class you sample.
        min_points: database objects with fewer LiDAR points are never sampled.
        filter_difficulty: database objects with these KITTI difficulties are
            never sampled (OpenPCDet drops -1, i.e. none of easy/moderate/hard).
        database: folder of the database; relative paths are relative to the
            dataset root (``build_database`` writes ``ROOT/gt_database``).
        database_split: which split's database to read (``train``).
        ground: where a pasted object stands: ``"box"`` keeps its original
            box z (KITTI frames share the sensor height, so the source box's
            bottom is on the ground; OpenPCDet without road planes does this),
            ``"scene"`` moves its bottom to the local ground height estimated
            from the target scene's points around it.
        remove_overlapping_points: delete scene points inside a pasted box.
    """

    enabled: bool = True
    sample_groups: dict[str, int] = field(default_factory=_default_sample_groups)
    min_points: int = 5
    filter_difficulty: list[int] = field(default_factory=lambda: [-1])
    database: str = "gt_database"
    database_split: str = "train"
    ground: Literal["box", "scene"] = "box"
    remove_overlapping_points: bool = True

    def __post_init__(self) -> None:
        if self.min_points < 0:
            raise ValueError(f"min_points must be >= 0, got {self.min_points}")
        bad = {k: v for k, v in self.sample_groups.items() if v < 0}
        if bad:
            raise ValueError(f"sample_groups counts must be >= 0, got {bad}")


@dataclass
class DataConfig:
    """The data section of a run config.

    Attributes:
        classes: target class names; label k (1..K) is ``classes[k-1]``.
        point_cloud_range: (x0, y0, z0, x1, y1, z1) metres, LiDAR frame.
        voxel_size: (vx, vy, vz) metres.
        max_points_per_voxel: points averaged into one voxel (the first ones
            in point order; training shuffles the points first).
        max_voxels_train / max_voxels_test: voxel caps; in training the kept
            voxels are a random subset (training RNG), at test the voxels
            holding the earliest points (deterministic).
        fov_crop: keep only points that project inside the camera image with
            positive depth (KITTI labels only cover the camera FOV).
        filter_gt_outside_range: in training drop GT boxes whose centre lies
            outside ``point_cloud_range`` (OpenPCDet ``mask_boxes_outside_range``).
        min_points_in_gt: in training drop GT boxes with fewer points inside
            (after cropping); 0 keeps every box (OpenPCDet keeps them).
        format: the dataset layout: ``kitti`` (``training/velodyne``, ``label_2``,
            ``calib``), ``custom`` (camera-free: ``points/``, ``labels/`` in the LiDAR
            frame; ``parta2.data.custom``) or ``auto`` (``custom`` when the root has
            ``points/`` and no ``training/``, else ``kitti``).
        point_dims: float32 values per point of a ``.bin`` file (x, y, z, intensity
            first; the rest ignored): KITTI 4, nuScenes ``.pcd.bin`` 5. ``None``: 4,
            and a file whose size is no multiple of 16 bytes or whose 4th values are
            negative (not intensities) is refused, naming ``data.point_dims`` /
            ``--point-dims``: the count is never guessed from the file size.
        intensity_max: the sensor's full-scale intensity; intensities are divided by
            it so the model sees 0-1 (KITTI 1, nuScenes and most sensors 255). A frame
            with an intensity above it is refused, naming this key; 0: the sensor has
            no usable intensity, every intensity is set to 0.
        ignore_classes: ``custom`` layout: label classes that are not targets (their
            boxes are obstacles for GT sampling, their points stay). Any other label
            class outside ``classes`` is an error naming it and its file and line.
        skip_bad_frames: a malformed frame (corrupt .bin, bad label, NaN
            points, zero-size box, no point in range) is skipped with a
            warning instead of raising ``DataFormatError``.
        seed: base seed of the per-sample training RNG (derived from
            ``(seed, epoch, index)``).
        augment: global augmentations.
        sampler: ground-truth sampling.
    """

    classes: list[str] = field(default_factory=lambda: list(DEFAULT_CLASSES))
    point_cloud_range: tuple[float, float, float, float, float, float] = (
        0.0, -40.0, -3.0, 70.4, 40.0, 1.0,
    )
    voxel_size: tuple[float, float, float] = (0.05, 0.05, 0.1)
    max_points_per_voxel: int = 5
    max_voxels_train: int = 16000
    max_voxels_test: int = 40000
    fov_crop: bool = True
    filter_gt_outside_range: bool = True
    min_points_in_gt: int = 0
    format: Literal["auto", "kitti", "custom"] = "auto"
    point_dims: int | None = None
    intensity_max: float = 1.0
    ignore_classes: list[str] = field(default_factory=list)
    skip_bad_frames: bool = False
    seed: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)

    def __post_init__(self) -> None:
        if not self.classes:
            raise ValueError("classes must not be empty")
        r = self.point_cloud_range
        if not (r[3] > r[0] and r[4] > r[1] and r[5] > r[2]):
            raise ValueError(f"point_cloud_range must be (x0, y0, z0, x1, y1, z1), got {r}")
        if min(self.voxel_size) <= 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if self.max_points_per_voxel < 1:
            raise ValueError("max_points_per_voxel must be >= 1")
        if self.max_voxels_train < 1 or self.max_voxels_test < 1:
            raise ValueError("max_voxels_train/max_voxels_test must be >= 1")
        if self.point_dims is not None and self.point_dims < 3:
            raise ValueError(f"point_dims must be >= 3 (x, y, z first), got {self.point_dims}")
        if not self.intensity_max >= 0:
            raise ValueError(f"intensity_max must be >= 0 (0: no intensity), got "
                             f"{self.intensity_max}")
        both = sorted(set(self.classes) & set(self.ignore_classes))
        if both:
            raise ValueError(f"ignore_classes names target classes: {both}")

    def max_voxels(self, training: bool) -> int:
        """The voxel cap of the mode."""
        return self.max_voxels_train if training else self.max_voxels_test

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """(nx, ny, nz) voxels along x, y, z (rounded)."""
        r, v = self.point_cloud_range, self.voxel_size
        return tuple(  # type: ignore[return-value]
            int(round((r[i + 3] - r[i]) / v[i])) for i in range(3)
        )

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        """(D, H, W) = (nz, ny, nx) of the voxel grid, e.g. (40, 1600, 1408)."""
        nx, ny, nz = self.grid_size
        return (nz, ny, nx)
