"""Point-cloud readers of parta2 detect: .bin, .npy, .pcd (ascii, binary, binary_compressed)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from parta2.data.kitti import write_velodyne
from parta2.data.pointcloud_io import lzf_decompress, read_pcd, read_points, write_pcd
from parta2.errors import DataFormatError


@pytest.fixture
def points():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 20, size=(500, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, 500)
    return pts


def test_all_formats_read_the_same_points(tmp_path, points):
    write_velodyne(tmp_path / "a.bin", points)
    np.save(tmp_path / "a.npy", points)
    write_pcd(tmp_path / "a.pcd", points, "binary")
    write_pcd(tmp_path / "b.pcd", points, "ascii")
    for name in ("a.bin", "a.npy", "a.pcd", "b.pcd"):
        got = read_points(tmp_path / name)
        assert got.dtype == np.float32 and np.array_equal(got, points), name


def _lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream of literal runs only (32 bytes max each)."""
    return b"".join(bytes([len(data[i:i + 32]) - 1]) + data[i:i + 32]
                    for i in range(0, len(data), 32))


def test_lzf_back_references():
    # literal "abc", then a back-reference of 9 bytes at distance 3 (overlapping copy)
    stream = bytes([2]) + b"abc" + bytes([0xE0, 0, 2])
    assert lzf_decompress(stream, 12) == b"abcabcabcabc"
    # short back-reference (length 3 = (1 << 5) + 2-offset encoding), distance 1
    assert lzf_decompress(bytes([0]) + b"x" + bytes([0x20, 0]), 4) == b"xxxx"
    with pytest.raises(ValueError):
        lzf_decompress(bytes([0x20, 5]), 3)  # reference before the start


def test_binary_compressed_pcd_with_extra_fields(tmp_path, points):
    n = len(points)
    ring = np.arange(n, dtype=np.uint16)
    # column-major fields: x y z intensity(double) ring
    cols = [points[:, 0].astype("<f4"), points[:, 1].astype("<f4"), points[:, 2].astype("<f4"),
            points[:, 3].astype("<f8"), ring.astype("<u2")]
    raw = b"".join(c.tobytes() for c in cols)
    comp = _lzf_literals(raw)
    head = (f"VERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 8 2\nTYPE F F F F U\n"
            f"COUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
            "DATA binary_compressed\n").encode()
    (tmp_path / "c.pcd").write_bytes(head + struct.pack("<II", len(comp), len(raw)) + comp)
    assert np.array_equal(read_pcd(tmp_path / "c.pcd"), points)


def test_pcd_layouts(tmp_path):
    # organised cloud with NaN holes, an rgb field before xyz, a COUNT 2 field, no intensity
    rows = [(1.0, 0.5, 1.0, 2.0, 3.0, 7, 8), (2.0, 0.5, float("nan"), 0.0, 0.0, 1, 2),
            (3.0, 0.5, 4.0, 5.0, 6.0, 3, 4), (4.0, 0.5, 7.0, 8.0, 9.0, 5, 6)]
    text = ("FIELDS rgb i x y z extra\nSIZE 4 4 4 4 4 4\nTYPE F F F F F I\nCOUNT 1 1 1 1 1 2\n"
            "WIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA ascii\n"
            + "".join(" ".join(str(v) for v in r) + "\n" for r in rows))
    (tmp_path / "o.pcd").write_text(text)
    got = read_points(tmp_path / "o.pcd")
    assert np.array_equal(got, np.array([[1, 2, 3, .5], [4, 5, 6, .5], [7, 8, 9, .5]], np.float32))
    (tmp_path / "o.pcd").write_text(text.replace("rgb i x", "rgb i q"))
    with pytest.raises(DataFormatError, match="no field 'x'"):
        read_points(tmp_path / "o.pcd")


def test_bad_files(tmp_path, points):
    write_pcd(tmp_path / "t.pcd", points, "binary")
    raw = (tmp_path / "t.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(raw[:-10])
    with pytest.raises(DataFormatError, match="truncated"):
        read_points(tmp_path / "t.pcd")
    (tmp_path / "x.ply").write_bytes(b"")
    with pytest.raises(DataFormatError, match="unsupported"):
        read_points(tmp_path / "x.ply")
    np.save(tmp_path / "v.npy", np.zeros(5))
    with pytest.raises(DataFormatError, match="N, C>=3"):
        read_points(tmp_path / "v.npy")
    with pytest.raises(FileNotFoundError):
        read_points(tmp_path / "missing.bin")


def test_npy_with_three_columns_and_nan_rows(tmp_path):
    arr = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6]], np.float64)
    np.save(tmp_path / "p.npy", arr)
    with pytest.warns(UserWarning, match="dropped 1"):
        got = read_points(tmp_path / "p.npy")
    assert np.array_equal(got, np.array([[1, 2, 3, 0], [4, 5, 6, 0]], np.float32))
