"""Fixtures of tests/viz (helpers in viz_helpers.py, importable by name)."""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from viz_helpers import CAR, kitti_objects, scene  # noqa: E402

from parta2.data.kitti import (  # noqa: E402
    Calibration,
    write_calib,
    write_label,
    write_split,
    write_velodyne,
)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """A KITTI layout of 2 val frames (000000, 000001) with one car each, plus
    ``results/`` (a KITTI result folder holding a detection for 000000 only)."""
    root = tmp_path_factory.mktemp("kitti")
    calib = Calibration.typical()
    for i, fid in enumerate(["000000", "000001"]):
        pts, _ = scene(i)
        write_velodyne(root / "training" / "velodyne" / f"{fid}.bin", pts)
        write_calib(root / "training" / "calib" / f"{fid}.txt", calib)
        write_label(root / "training" / "label_2" / f"{fid}.txt",
                    kitti_objects(CAR, ["Car"], calib))
    write_split(root / "ImageSets" / "val.txt", ["000000", "000001"])
    det = CAR + np.array([0.4, 0.2, 0, 0, 0, 0, 0.05])
    write_label(root / "results" / "000000.txt", kitti_objects(det, ["Car"], calib, [0.87]))
    return root
