"""parta2.data.kitti.io: velodyne, label/result, split and image-size files."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parta2.data.kitti import (
    DEFAULT_IMAGE_SIZE,
    KittiObject,
    format_label_line,
    image_size,
    parse_label_line,
    read_label,
    read_split,
    read_velodyne,
    write_label,
    write_split,
    write_velodyne,
)
from parta2.data.kitti.io import read_label_arrays
from parta2.errors import DataFormatError

GT_LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"
DC_LINE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"


# --------------------------------------------------------------------------- velodyne


def test_velodyne_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    write_velodyne(tmp_path / "a" / "000001.bin", pts)
    back = read_velodyne(tmp_path / "a" / "000001.bin")
    assert back.dtype == np.float32 and back.shape == (100, 4)
    np.testing.assert_array_equal(back, pts)
    write_velodyne(tmp_path / "t.bin", torch.from_numpy(pts).double())
    np.testing.assert_array_equal(read_velodyne(tmp_path / "t.bin"), pts)


def test_velodyne_is_little_endian_float32(tmp_path):
    (tmp_path / "x.bin").write_bytes(struct.pack("<4f", 1.0, 2.0, 3.0, 0.5))
    np.testing.assert_array_equal(read_velodyne(tmp_path / "x.bin"), [[1.0, 2.0, 3.0, 0.5]])


def test_empty_velodyne(tmp_path):
    (tmp_path / "e.bin").write_bytes(b"")
    assert read_velodyne(tmp_path / "e.bin").shape == (0, 4)


def test_truncated_velodyne_names_the_file(tmp_path):
    path = tmp_path / "000007.bin"
    path.write_bytes(np.zeros(10, np.float32).tobytes()[:-2])
    with pytest.raises(DataFormatError, match="000007.bin.*multiple of 16"):
        read_velodyne(path)


def test_nonfinite_velodyne_rows(tmp_path):
    pts = np.ones((5, 4), np.float32)
    pts[1, 2] = np.nan
    pts[3, 0] = np.inf
    write_velodyne(tmp_path / "n.bin", pts)
    with pytest.raises(DataFormatError, match="n.bin: 2 of 5 points"):
        read_velodyne(tmp_path / "n.bin")
    with pytest.warns(UserWarning, match="dropped 2 points"):
        kept = read_velodyne(tmp_path / "n.bin", allow_nonfinite=True)
    assert kept.shape == (3, 4)


def test_write_velodyne_checks_shape(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        write_velodyne(tmp_path / "bad.bin", np.zeros((3, 3)))


def test_missing_velodyne_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_velodyne(tmp_path / "nope.bin")


# --------------------------------------------------------------------------- labels


def test_read_label_fields(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text(GT_LINE + "\n" + DC_LINE + "\n\n")
    car, dc = read_label(path)
    assert car.type == "Car" and car.truncated == 0.0 and car.occluded == 0
    assert car.alpha == -1.58 and car.rotation_y == -1.59 and car.score is None
    np.testing.assert_array_equal(car.bbox, [587.01, 173.33, 614.12, 200.12])
    np.testing.assert_array_equal(car.dimensions, [1.65, 1.67, 3.64])  # h, w, l
    np.testing.assert_array_equal(car.location, [-0.65, 1.71, 46.70])
    assert car.height_px == pytest.approx(200.12 - 173.33)
    assert dc.type == "DontCare" and dc.occluded == -1 and dc.rotation_y == -10


def test_result_line_has_a_score(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text(GT_LINE + " 0.93\n")
    (obj,) = read_label(path, with_score=True)
    assert obj.score == 0.93
    path.write_text(GT_LINE + "\n")
    with pytest.raises(DataFormatError, match=r"r.txt:1: expected 16 fields, got 15"):
        read_label(path, with_score=True)


@pytest.mark.parametrize("line, reason", [
    (GT_LINE.rsplit(" ", 1)[0], "expected 15 or 16 fields, got 14"),
    (GT_LINE + " 0.5 7", "expected 15 or 16 fields, got 17"),
    (GT_LINE.replace("46.70", "4x.70"), "location z is not a number"),
    (GT_LINE.replace("46.70", "nan"), "location z is not a number"),
    (GT_LINE.replace("46.70", "1e999"), "location z is out of range"),
    (GT_LINE.replace("Car 0.00 0", "Car 0.00 1.5"), "occluded must be an integer"),
    (GT_LINE.replace("46.70", "4_6"), "location z is not a number"),
])
def test_malformed_label_line_names_file_and_line(tmp_path, line, reason):
    path = tmp_path / "000123.txt"
    path.write_text(GT_LINE + "\n\n" + line + "\n")
    with pytest.raises(DataFormatError, match=f"000123.txt:3: {reason}"):
        read_label(path)


def test_non_utf8_label(tmp_path):
    path = tmp_path / "b.txt"
    path.write_bytes(GT_LINE.encode() + b"\n\xff\xfe\n")
    with pytest.raises(DataFormatError, match="b.txt:2: not UTF-8"):
        read_label(path)


def _objects():
    return [
        KittiObject("Car", 0.12, 1, -1.5, (1.0, 2.5, 100.25, 80.0), (1.5, 1.6, 3.9),
                    (1.0, 1.7, 30.123456789), 0.3),
        KittiObject("Pedestrian", 0.0, 0, 0.1, (10, 20, 30, 90), (1.7, 0.6, 0.8),
                    (-3.0, 1.6, 12.0), -3.1, score=0.987654321),
        KittiObject("DontCare", -1, -1, -10, (5, 6, 7, 8)),
    ]


def test_label_round_trip_is_exact(tmp_path):
    objs = _objects()
    write_label(tmp_path / "l" / "x.txt", objs)
    assert read_label(tmp_path / "l" / "x.txt") == objs
    rng = np.random.default_rng(1)
    many = [KittiObject("Car", *rng.random(1), 2, *rng.normal(size=1), rng.normal(size=4) * 100,
                        rng.random(3), rng.normal(size=3) * 30, *rng.normal(size=1),
                        score=float(rng.random())) for _ in range(50)]
    write_label(tmp_path / "m.txt", many)
    assert read_label(tmp_path / "m.txt") == many


def test_label_writer_kitti_precision(tmp_path):
    write_label(tmp_path / "p.txt", _objects()[:1], precision=2)
    text = (tmp_path / "p.txt").read_text()
    assert text == "Car 0.12 1 -1.50 1.00 2.50 100.25 80.00 1.50 1.60 3.90 1.00 1.70 30.12 0.30\n"
    dc = KittiObject("DontCare", -1, -1, -10, (1, 2, 3, 4))
    assert format_label_line(dc, 2).endswith("-1.00 -1.00 -1.00 -1000.00 -1000.00 -1000.00 -10.00")


def test_label_writer_rejects_bad_objects(tmp_path):
    with pytest.raises(ValueError, match="one non-empty token"):
        write_label(tmp_path / "x.txt", [KittiObject("Big car")])
    with pytest.raises(ValueError, match="NaN/inf"):
        write_label(tmp_path / "x.txt", [KittiObject("Car", alpha=float("nan"))])
    with pytest.raises(ValueError, match="bbox must have 4"):
        KittiObject("Car", bbox=(1, 2, 3))


def test_read_label_arrays(tmp_path):
    write_label(tmp_path / "a.txt", _objects())
    types, values = read_label_arrays(tmp_path / "a.txt")
    assert types == ["Car", "Pedestrian", "DontCare"] and values.shape == (3, 15)
    assert np.isnan(values[0, 14]) and values[1, 14] == 0.987654321
    (tmp_path / "e.txt").write_text("")
    assert read_label_arrays(tmp_path / "e.txt")[1].shape == (0, 15)


_TOKEN = st.one_of(
    st.sampled_from(["0", "-1", "1.5", "-10", "1e3", "nan", "inf", "-", ".", "1.", ".5", "x",
                     "Car", "DontCare", "1,5", "0x10", "1_0", "٣", "", " ", "\t", "\x00"]),
    st.text(max_size=6),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_TOKEN, min_size=0, max_size=18), st.sampled_from([None, True, False]))
def test_fuzzed_label_lines_parse_or_raise_data_format_error(tokens, with_score):
    _parse_or_data_format_error(" ".join(tokens), with_score)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 16), _TOKEN), max_size=3),
       st.sampled_from([None, True, False]), st.booleans())
def test_fuzzed_edits_of_a_valid_line(tmp_path_factory, edits, with_score, add_score):
    tokens = (GT_LINE + (" 0.5" if add_score else "")).split()
    for i, tok in edits:
        if i < len(tokens):
            tokens[i] = tok
        else:
            tokens.append(tok)
    line = " ".join(tokens)
    obj = _parse_or_data_format_error(line, with_score)
    if "\n" in line or "\r" in line:
        return  # several lines in a file
    # the file reader's fast path agrees with the line parser
    path = tmp_path_factory.mktemp("ed") / "000000.txt"
    path.write_bytes(line.encode("utf-8", "surrogatepass"))
    try:
        objs = read_label(path, with_score)
    except DataFormatError:
        assert obj is None
    else:
        assert objs == ([] if obj is None and not line.split() else [obj])


def _parse_or_data_format_error(line, with_score):
    try:
        obj = parse_label_line(line, "f.txt:1", with_score)
    except DataFormatError as exc:
        assert str(exc).startswith("f.txt:1: ")
        return None
    assert isinstance(obj, KittiObject)
    assert np.isfinite(obj.bbox).all() and np.isfinite(obj.location).all()
    assert len(line.split()) in (15, 16)
    return obj


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_fuzzed_label_files_parse_or_raise_data_format_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fz") / "000000.txt"
    path.write_bytes(data)
    try:
        read_label(path)
    except DataFormatError as exc:
        assert "000000.txt:" in str(exc)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(min_value=-1e6, max_value=1e6), min_size=14, max_size=14),
       st.integers(-1, 3), st.one_of(st.none(), st.floats(-1e3, 1e3)))
def test_fuzzed_objects_round_trip(tmp_path_factory, vals, occ, score):
    obj = KittiObject("Cyclist", vals[0], occ, vals[1], vals[2:6], vals[6:9], vals[9:12], vals[12],
                      score)
    path = tmp_path_factory.mktemp("rt") / "o.txt"
    write_label(path, [obj])
    assert read_label(path) == [obj]


# --------------------------------------------------------------------------- splits, image sizes


def test_split_round_trip(tmp_path):
    ids = ["000000", "000003", "007480"]
    write_split(tmp_path / "ImageSets" / "val.txt", ids)
    assert read_split(tmp_path / "ImageSets" / "val.txt") == ids
    (tmp_path / "s.txt").write_text("000001\n\n  000002  \r\n")
    assert read_split(tmp_path / "s.txt") == ["000001", "000002"]


def test_split_errors(tmp_path):
    (tmp_path / "s.txt").write_text("000001\n000002 000003\n")
    with pytest.raises(DataFormatError, match="s.txt:2: expected one frame id"):
        read_split(tmp_path / "s.txt")
    with pytest.raises(ValueError):
        write_split(tmp_path / "t.txt", ["a b"])


def _png(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def test_image_size_from_png_header_or_default(tmp_path):
    assert image_size(tmp_path, "000000") == DEFAULT_IMAGE_SIZE == (375, 1242)
    (tmp_path / "image_2").mkdir()
    (tmp_path / "image_2" / "000001.png").write_bytes(_png(1224, 370))
    assert image_size(tmp_path, "000001") == (370, 1224)
    (tmp_path / "image_2" / "000002.png").write_bytes(b"GIF89a" + bytes(30))
    with pytest.raises(DataFormatError, match="000002.png: not a PNG"):
        image_size(tmp_path, "000002")
