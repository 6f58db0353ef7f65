"""KITTI format: readers/writers (``io``), calibration (``calibration``), the file boundary
(``frame``: a frame's files -> Frame, label objects <-> LiDAR boxes). The dataset built on
them (GT sampling, augmentation, voxels) is :class:`parta2.data.dataset.KittiDataset`.

Public names are re-exported here, one import line per module.
"""
# ruff: noqa: F401, I001  (re-exports: the package's public API, one line per module)

from parta2.data.kitti.calibration import Calibration, read_calib, write_calib
from parta2.data.kitti.io import DEFAULT_IMAGE_SIZE, KittiObject, image_size, format_label_line, parse_label_line, read_label, write_label, read_split, read_velodyne, write_split, write_velodyne
