"""Point-cloud files for inference: KITTI ``.bin``, NumPy ``.npy`` and PCD ``.pcd``.

:func:`read_points` returns (N, 4) float32 ``x, y, z, intensity`` in the
LiDAR frame (DESIGN.md §2) whatever the format:

* ``.bin``: KITTI velodyne (``parta2.data.kitti.read_velodyne``).
* ``.npy``: an (N, C) real (integer or floating) array, C >= 3: columns x, y,
  z[, intensity, ...]; without a 4th column the intensity is 0; columns past
  the 4th are ignored. Complex, boolean, object and structured arrays are refused.
* ``.pcd``: the Point Cloud Library format, ``DATA ascii``, ``binary`` or
  ``binary_compressed`` (LZF), any field layout: ``x y z`` are required; the
  intensity is the field named ``intensity`` (or ``i``, ``reflectance``,
  ``remission``), else 0. ``SIZE``/``TYPE``/``COUNT`` are honoured (F 4/8,
  I/U 1/2/4/8); organised clouds (HEIGHT > 1) are flattened.

Rows with a NaN/inf coordinate are dropped (PCD marks missing returns that
way; for ``.bin``/``.npy`` a warning says how many). Intensities are passed
through unscaled: KITTI's are in [0, 1]; a sensor reporting 0-255 must be
rescaled by the caller to match a KITTI-trained model.
"""

from __future__ import annotations

import errno
import warnings
from pathlib import Path

import numpy as np

from parta2.errors import DataFormatError

__all__ = ["read_points", "check_point_array", "read_pcd", "write_pcd", "lzf_decompress", "SUPPORTED_SUFFIXES"]

SUPPORTED_SUFFIXES = (".bin", ".npy", ".pcd")
_INTENSITY_NAMES = ("intensity", "i", "reflectance", "remission")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2",
              ("I", 4): "<i4", ("I", 8): "<i8", ("U", 1): "u1", ("U", 2): "<u2",
              ("U", 4): "<u4", ("U", 8): "<u8"}


def check_point_array(arr: np.ndarray, where: str) -> None:
    """Refuse what is not an (N, C>=3) array of real numbers (``x, y, z[, intensity, ...]``).

    Complex (the imaginary part would be dropped silently), boolean, string, object and
    structured arrays, and any other shape, raise :class:`DataFormatError` naming ``where``.
    """
    kind = arr.dtype.kind
    if arr.dtype.names is not None or kind not in "fiu":
        what = {"c": "complex", "b": "boolean", "U": "string", "S": "bytes", "O": "object",
                "V": "structured", "M": "datetime", "m": "timedelta"}.get(kind, str(arr.dtype))
        raise DataFormatError(f"{where}: expected an array of real numbers (x, y, z[, intensity]),"
                              f" got {what} values ({arr.dtype})")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataFormatError(f"{where}: expected an (N, C>=3) array (x, y, z[, intensity] per "
                              f"row), got shape {tuple(arr.shape)}")


def _finite_rows(points: np.ndarray, path: Path, warn: bool) -> np.ndarray:
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any():
        if warn:
            warnings.warn(f"{path}: dropped {int(bad.sum())} points with NaN/inf coordinates",
                          stacklevel=3)
        points = points[~bad]
    points[:, 3] = np.nan_to_num(points[:, 3], nan=0.0, posinf=0.0, neginf=0.0)
    return points


def read_points(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` from a ``.bin``, ``.npy`` or ``.pcd`` file.

    Raises:
        DataFormatError: unknown suffix, or a malformed file (the message names it).
        FileNotFoundError: no such file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "no such point-cloud file", str(path))
    suffix = path.suffix.lower()
    if suffix == ".bin":
        from parta2.data.kitti import read_velodyne

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pts = read_velodyne(path, allow_nonfinite=True)
        return _finite_rows(pts.copy(), path, warn=True) if len(pts) else pts
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise DataFormatError(f"{path}: not a readable .npy array ({exc})") from exc
        check_point_array(arr, str(path))
        pts = np.zeros((arr.shape[0], 4), np.float32)
        pts[:, : min(4, arr.shape[1])] = arr[:, :4]
        return _finite_rows(pts, path, warn=True)
    if suffix == ".pcd":
        return read_pcd(path)
    raise DataFormatError(f"{path}: unsupported point-cloud format {suffix!r} "
                          f"(expected one of {', '.join(SUPPORTED_SUFFIXES)})")


# --------------------------------------------------------------------------- PCD


def _parse_header(raw: bytes, path: Path) -> tuple[dict, int]:
    """Header fields (upper-case keys -> token lists) and the byte offset of the data."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataFormatError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, pos


def _pcd_dtype(header: dict, path: Path) -> tuple[np.dtype, list[str], int]:
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        n = int(header.get("POINTS", [str(width * height)])[0])
    except (KeyError, ValueError, IndexError) as exc:
        raise DataFormatError(f"{path}: malformed PCD header ({exc!r})") from exc
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataFormatError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
    if len(set(fields)) != len(fields):  # e.g. several "_" padding fields: make unique
        fields = [f if fields.count(f) == 1 else f"{f}__{i}" for i, f in enumerate(fields)]
    parts = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        if (t, s) not in _PCD_TYPES:
            raise DataFormatError(f"{path}: PCD field {f!r} has unsupported TYPE {t} SIZE {s}")
        parts.append((f, _PCD_TYPES[(t, s)], (c,)) if c > 1 else (f, _PCD_TYPES[(t, s)]))
    return np.dtype(parts), fields, n


def lzf_decompress(data: bytes, expected: int) -> bytes:
    """Decode an LZF stream (liblzf format, as PCL's ``binary_compressed``) of ``expected`` bytes."""
    out = bytearray()
    ip, n = 0, len(data)
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if ip + run > n:
                raise ValueError("literal run past the end of the input")
            out += data[ip:ip + run]
            ip += run
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError("truncated back-reference")
            length += data[ip]
            ip += 1
        if ip >= n:
            raise ValueError("truncated back-reference")
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[ip] - 1
        ip += 1
        length += 2
        if ref < 0:
            raise ValueError("back-reference before the start of the output")
        while length > 0:  # the source may overlap what is being written
            chunk = out[ref:ref + length]
            out += chunk
            ref += len(chunk)
            length -= len(chunk)
    if len(out) != expected:
        raise ValueError(f"decoded {len(out)} bytes, expected {expected}")
    return bytes(out)


def read_pcd(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` from a PCD file (ascii/binary/binary_compressed)."""
    path = Path(path)
    raw = path.read_bytes()
    header, offset = _parse_header(raw, path)
    dtype, fields, n = _pcd_dtype(header, path)
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    if kind == "ascii":
        text = raw[offset:].decode("ascii", errors="replace")
        try:
            flat = np.array(text.split(), dtype=np.float64)
        except ValueError as exc:
            raise DataFormatError(f"{path}: non-numeric value in PCD ascii data ({exc})") from exc
        cols = sum(int(np.prod(dtype[f].shape or (1,))) for f in dtype.names)
        if flat.size != n * cols:
            raise DataFormatError(f"{path}: PCD ascii data has {flat.size} values, "
                                  f"expected {n} points x {cols}")
        table = flat.reshape(n, cols)
        starts = np.cumsum([0] + [int(np.prod(dtype[f].shape or (1,))) for f in dtype.names])
        column = {f: table[:, starts[i]] for i, f in enumerate(dtype.names)}
    elif kind == "binary":
        need = n * dtype.itemsize
        if len(raw) - offset < need:
            raise DataFormatError(f"{path}: PCD binary data is truncated "
                                  f"({len(raw) - offset} of {need} bytes)")
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=offset)
        column = {f: _first(rec[f]) for f in dtype.names}
    elif kind == "binary_compressed":
        if len(raw) - offset < 8:
            raise DataFormatError(f"{path}: PCD binary_compressed data is truncated")
        csize, usize = np.frombuffer(raw, dtype="<u4", count=2, offset=offset)
        try:
            data = lzf_decompress(raw[offset + 8: offset + 8 + int(csize)], int(usize))
        except ValueError as exc:
            raise DataFormatError(f"{path}: corrupt binary_compressed PCD data ({exc})") from exc
        if int(usize) != n * dtype.itemsize:
            raise DataFormatError(f"{path}: PCD binary_compressed size {int(usize)} does not match "
                                  f"{n} points x {dtype.itemsize} bytes")
        column, pos = {}, 0  # column-major: all of field 1, then all of field 2, ...
        for f in dtype.names:
            sub = dtype[f]
            arr = np.frombuffer(data, dtype=sub.base, count=n * int(np.prod(sub.shape or (1,))),
                                offset=pos)
            pos += arr.nbytes
            column[f] = arr.reshape(n, -1)[:, 0]
    else:
        raise DataFormatError(f"{path}: unsupported PCD DATA {kind!r}")
    missing = [a for a in "xyz" if a not in column]
    if missing:
        raise DataFormatError(f"{path}: PCD has no field {missing[0]!r} (FIELDS {' '.join(fields)})")
    pts = np.zeros((n, 4), np.float32)
    for i, a in enumerate("xyz"):
        pts[:, i] = column[a]
    name = next((f for f in _INTENSITY_NAMES if f in column), None)
    if name is not None:
        pts[:, 3] = column[name]
    return _finite_rows(pts, path, warn=False)


def _first(values: np.ndarray) -> np.ndarray:
    """The first component of a possibly multi-count field."""
    return values.reshape(len(values), -1)[:, 0] if values.ndim > 1 else values


def write_pcd(path: str | Path, points: np.ndarray, data: str = "binary") -> None:
    """Write (N, 4) ``x y z intensity`` float32 as PCD v0.7 (``data``: ``ascii`` or ``binary``)."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 4)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
            f"DATA {data}\n")
    if data == "ascii":
        import io

        buf = io.StringIO()
        np.savetxt(buf, pts, fmt="%.9g")  # 9 significant digits round-trip float32 exactly
        body = buf.getvalue().encode()
    elif data == "binary":
        body = pts.tobytes()
    else:
        raise ValueError(f"write_pcd: data must be 'ascii' or 'binary', got {data!r}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(head.encode() + body)
