"""One frame loader for both dataset layouts: KITTI (``parta2.data.kitti.frame``) and the
camera-free one (``parta2.data.custom``), chosen by ``data.format``.

The dataset (``KittiDataset``), the GT database (``parta2 prepare``) and evaluation's input
check read frames through :class:`FrameSource`, so that the layout is decided once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parta2.data.config import DataConfig
from parta2.data.custom import custom_split_ids, load_custom_frame, resolve_format
from parta2.data.kitti.frame import load_raw_frame, split_dir_and_ids
from parta2.errors import ConfigError
from parta2.structures import Frame

__all__ = ["FrameSource"]


@dataclass
class FrameSource:
    """The frames of one split of a dataset root, in either layout.

    Attributes:
        root: the dataset root.
        split: ``ImageSets/{split}.txt``.
        format: ``"kitti"`` or ``"custom"`` (resolved from ``cfg.format``).
        data_dir: where the frame files are (``ROOT/training`` or ``ROOT/testing`` for
            KITTI, ``ROOT`` for the camera-free layout).
        frame_ids: the split's ids.
        cfg: the data config (point_dims, intensity_max, ignore_classes, fov_crop).
        classes: target classes.
    """

    root: Path
    split: str
    format: str
    data_dir: Path
    frame_ids: list[str]
    cfg: DataConfig
    classes: list[str]

    @classmethod
    def open(cls, root: str | Path, split: str, cfg: DataConfig,
             classes: Sequence[str] | None = None) -> FrameSource:
        """Resolve the layout of ``root`` (``cfg.format``) and read the split's ids.

        Raises:
            DataFormatError: no split file; ``custom`` without ``points/``.
            ConfigError: ``fov_crop`` on the camera-free layout (it has no camera).
        """
        root = Path(root)
        fmt = resolve_format(root, cfg.format)
        if fmt == "custom":
            if cfg.fov_crop:
                raise ConfigError(
                    f"data.fov_crop is true but {root} is a camera-free (custom layout) dataset "
                    "with no camera to crop to: set data.fov_crop: false")
            data_dir, ids = root, custom_split_ids(root, split)
        else:
            data_dir, ids = split_dir_and_ids(root, split)
        return cls(root, split, fmt, data_dir, ids, cfg,
                   list(classes) if classes is not None else list(cfg.classes))

    def load(self, index: int, fov_crop: bool | None = None,
             point_cloud_range: Sequence[float] | None = None,
             count_points: bool = True) -> tuple[Frame, np.ndarray]:
        """``(frame, obstacles)`` of frame ``index`` as the layout's loader returns it
        (``load_raw_frame`` / ``load_custom_frame``). ``fov_crop`` None: the config's;
        ``count_points``: camera-free frames count the points of their labelled boxes (what
        the metric's points-in-box difficulty reads; training does not need it)."""
        fid = self.frame_ids[index]
        c = self.cfg
        if self.format == "custom":
            return load_custom_frame(self.data_dir, fid, self.classes, c.ignore_classes,
                                     point_cloud_range, c.point_dims, c.intensity_max,
                                     count_points)
        return load_raw_frame(self.data_dir, fid, self.classes,
                              c.fov_crop if fov_crop is None else fov_crop, point_cloud_range,
                              c.point_dims, c.intensity_max)
