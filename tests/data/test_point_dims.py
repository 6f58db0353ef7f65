"""Sensor files other than KITTI's: ``.bin`` of ``point_dims`` float32 and the intensity scale.

The nuScenes case of issue 21: a 34 688-point ``.pcd.bin`` sweep (5 float32 a point:
x y z intensity ring, intensities 0-255) is 693 760 bytes, a whole number (43 360) of
KITTI's 16-byte records, and used to be read as 43 360 points of garbage with exit 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from parta2.cli import main
from parta2.data.config import DataConfig
from parta2.data.kitti.frame import read_frame_files
from parta2.data.pointcloud_io import read_bin, read_points, scale_intensity
from parta2.errors import DataFormatError

N_NUSCENES = 34_688


def nuscenes_sweep(n: int = N_NUSCENES, seed: int = 0) -> np.ndarray:
    """(n, 5) float32 like a nuScenes LIDAR_TOP sweep: 360 deg, sensor 1.8 m up, 0-255, ring."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-np.pi, np.pi, n)
    dist = rng.uniform(2, 60, n)
    return np.stack([dist * np.cos(ang), dist * np.sin(ang), rng.uniform(-2.0, 1.0, n),
                     rng.integers(0, 256, n).astype(np.float64), rng.integers(0, 32, n)],
                    1).astype("<f4")


def test_a_nuscenes_sweep_is_refused_without_point_dims_and_read_with_it(tmp_path):
    raw = nuscenes_sweep()
    path = tmp_path / "n015-sweep.pcd.bin"
    path.write_bytes(raw.tobytes())
    assert path.stat().st_size == 693_760 and path.stat().st_size % 16 == 0  # the trap
    with pytest.raises(DataFormatError, match=r"negative 4th value.*--point-dims") as exc:
        read_points(path)
    assert str(path) in str(exc.value) and "nuScenes" in str(exc.value)
    pts = read_points(path, point_dims=5)
    assert pts.shape == (N_NUSCENES, 4)
    np.testing.assert_array_equal(pts, raw[:, :4])
    scaled = read_points(path, point_dims=5, intensity_max=255)
    np.testing.assert_allclose(scaled[:, 3], raw[:, 3] / 255, rtol=1e-6)
    assert scaled[:, 3].max() <= 1.0
    with pytest.raises(DataFormatError, match=r"intensities span 0 to 255.*--intensity-max 255"):
        read_points(path, point_dims=5, intensity_max=1.0)


def test_a_size_that_fits_no_kitti_record_names_point_dims_and_the_counts_that_fit(tmp_path):
    path = tmp_path / "odd.bin"
    path.write_bytes(nuscenes_sweep(n=7)[:, :].tobytes())  # 140 bytes: 5 x 4 x 7
    with pytest.raises(DataFormatError, match=r"not a multiple of 16.*whole number of 5"
                                              r".*--point-dims"):
        read_bin(path)
    with pytest.raises(DataFormatError, match=r"not a multiple of 24 \(6 float32 per point"):
        read_bin(path, point_dims=6)
    path.write_bytes(b"\x00" * 30)
    with pytest.raises(DataFormatError, match="truncated, or give the value count"):
        read_bin(path)


def test_three_and_six_value_records(tmp_path):
    xyz = np.arange(12, dtype="<f4").reshape(4, 3)
    (tmp_path / "xyz.bin").write_bytes(xyz.tobytes())
    got = read_bin(tmp_path / "xyz.bin", point_dims=3)
    np.testing.assert_array_equal(got[:, :3], xyz)
    assert (got[:, 3] == 0).all()
    six = np.abs(np.random.default_rng(1).normal(size=(5, 6))).astype("<f4")
    (tmp_path / "six.bin").write_bytes(six.tobytes())
    np.testing.assert_array_equal(read_bin(tmp_path / "six.bin", point_dims=6), six[:, :4])


def test_intensity_rule_zero_drops_the_intensity_and_the_kitti_rule_refuses_255():
    pts = np.array([[1, 2, 3, 200.0], [4, 5, 6, 7.0]], np.float32)
    assert (scale_intensity(pts.copy(), 0.0, "x")[:, 3] == 0).all()
    with pytest.raises(DataFormatError, match=r"x: intensities span 7 to 200, outside "
                                              r"data.intensity_max 1 \(the KITTI scale"):
        scale_intensity(pts.copy(), 1.0, "x")
    np.testing.assert_allclose(scale_intensity(pts.copy(), 255.0, "x")[:, 3], [200 / 255, 7 / 255])
    with pytest.raises(ValueError, match="intensity_max"):
        DataConfig(intensity_max=-1)
    with pytest.raises(ValueError, match="point_dims"):
        DataConfig(point_dims=2)


def test_kitti_layout_frames_follow_the_data_config(tmp_path):
    from parta2.data.kitti import write_calib
    from parta2.data.synthetic import kitti_calibration

    d = tmp_path / "training"
    (d / "velodyne").mkdir(parents=True)
    write_calib(d / "calib" / "000000.txt", kitti_calibration())
    raw = nuscenes_sweep(n=1000)
    (d / "velodyne" / "000000.bin").write_bytes(raw.tobytes())
    with pytest.raises(DataFormatError, match=r"frame 000000 .*negative 4th value"):
        read_frame_files(d, "000000")
    with pytest.raises(DataFormatError, match=r"frame 000000 .*outside data.intensity_max 1"):
        read_frame_files(d, "000000", point_dims=5)
    pts, *_ = read_frame_files(d, "000000", point_dims=5, intensity_max=255)
    np.testing.assert_allclose(pts[:, 3], raw[:, 3] / 255, rtol=1e-6)


def test_detect_refuses_the_sweep_without_the_flag(tmp_path, capsys, monkeypatch):
    """Through the command: exit 1 naming --point-dims, before any detection is written."""
    from parta2.engine import inference

    sweep = tmp_path / "sweep.pcd.bin"
    sweep.write_bytes(nuscenes_sweep(n=500).tobytes())

    class _Cfg:
        class data:  # noqa: N801 - a stand-in for the checkpoint's DataConfig
            point_dims, intensity_max = None, 1.0

    class _Stub:
        cfg = _Cfg

        def detect(self, points, **kw):
            _Stub.seen = points
            return inference._empty(["Car"], kw.get("frame_id", ""))

    monkeypatch.setattr(inference.Detector, "from_checkpoint", classmethod(lambda c, *a, **k: _Stub()))
    out = tmp_path / "out"
    rc = main(["detect", "--checkpoint", "x.pt", str(sweep), "--out", str(out), "--format", "json"])
    err = capsys.readouterr().err
    assert rc == 1 and "--point-dims" in err and "sweep.pcd.bin" in err
    assert not list(out.glob("*.json"))
    rc = main(["detect", "--checkpoint", "x.pt", str(sweep), "--out", str(out), "--format", "json",
               "--point-dims", "5", "--intensity-max", "255"])
    assert rc == 0 and len(_Stub.seen) == 500 and _Stub.seen[:, 3].max() <= 1.0
    assert (out / "sweep.pcd.json").is_file()


def test_pcd_with_uint8_intensity_after_other_fields_follows_the_rule(tmp_path):
    """A PCD as a sensor driver writes it: intensity as uint8 0-255, after a ring field."""
    rows = np.array([(1.0, 0.0, 5.0, 3.0, 2.0, 200), (0.0, 0.0, 1.0, 2.0, 3.0, 17)])
    head = (b"VERSION 0.7\nFIELDS t ring x y z intensity\nSIZE 8 2 4 4 4 1\nTYPE F U F F F U\n"
            b"COUNT 1 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n")
    rec = np.zeros(2, dtype=[("t", "<f8"), ("ring", "<u2"), ("x", "<f4"), ("y", "<f4"),
                             ("z", "<f4"), ("intensity", "u1")])
    for name, col in zip(rec.dtype.names, rows.T):
        rec[name] = col
    (tmp_path / "s.pcd").write_bytes(head + rec.tobytes())
    got = read_points(tmp_path / "s.pcd", intensity_max=255)
    np.testing.assert_allclose(got, [[5, 3, 2, 200 / 255], [1, 2, 3, 17 / 255]], rtol=1e-6)
    with pytest.raises(DataFormatError, match="s.pcd: intensities span 17 to 200"):
        read_points(tmp_path / "s.pcd", intensity_max=1.0)


def test_las_points_and_intensity(tmp_path):
    laspy = pytest.importorskip("laspy")  # optional extra: parta2[las]
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    xyz = np.array([[10.0, -2.5, -1.2], [3.25, 4.0, 0.5]])
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = np.array([40000, 1200], np.uint16)
    las.write(tmp_path / "a.las")
    got = read_points(tmp_path / "a.las", intensity_max=65535)
    np.testing.assert_allclose(got[:, :3], xyz, atol=1e-3)
    np.testing.assert_allclose(got[:, 3], [40000 / 65535, 1200 / 65535], rtol=1e-6)
    with pytest.raises(DataFormatError, match="--intensity-max 65535"):
        read_points(tmp_path / "a.las", intensity_max=1.0)
