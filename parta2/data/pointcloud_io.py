"""Point-cloud files: ``.bin`` (KITTI, nuScenes, any float32 records), NumPy ``.npy``, PCD
``.pcd``, and the intensity scale.

:func:`read_points` returns (N, 4) float32 ``x, y, z, intensity`` in the
LiDAR frame (DESIGN.md §2) whatever the format:

* ``.bin``: little-endian float32 records of ``point_dims`` values, x y z
  intensity first, the rest ignored (:func:`read_bin`): KITTI 4, nuScenes
  ``.pcd.bin`` 5 (x y z intensity ring). The count is given (``data.point_dims``,
  ``--point-dims``), never guessed from the file size: without it a file is read
  as 4 values per point and refused when its size is no multiple of 16 bytes or
  when a 4th value is negative — what 5-value records read 4 at a time look like
  (the 4th column then cycles through x, y, z, ring and intensity), since a
  34 688-point nuScenes sweep (693 760 bytes) is also a whole number (43 360) of
  16-byte records.
* ``.npy``: an (N, C) real (integer or floating) array, C >= 3: columns x, y,
  z[, intensity, ...]; without a 4th column the intensity is 0; columns past
  the 4th are ignored. Complex, boolean, object and structured arrays are refused.
* ``.pcd``: the Point Cloud Library format, ``DATA ascii``, ``binary`` or
  ``binary_compressed`` (LZF), any field layout: ``x y z`` are required; the
  intensity is the field named ``intensity`` (or ``i``, ``reflectance``,
  ``remission``), else 0. ``SIZE``/``TYPE``/``COUNT`` are honoured (F 4/8,
  I/U 1/2/4/8); organised clouds (HEIGHT > 1) are flattened.

* ``.las`` / ``.laz`` (ASPRS LAS), with the optional ``laspy`` package (``pip install
  'parta2[las]'``; ``.laz`` also needs a LAZ backend, ``laspy[lazrs]``): the scaled
  ``x y z`` as stored (a georeferenced file must be moved to the sensor frame first) and
  the ``intensity`` field (usually 0-65535: give ``intensity_max``).

Rows with a NaN/inf coordinate are dropped (PCD marks missing returns that
way; for ``.bin``/``.npy`` a warning says how many). Intensities are passed
through unscaled unless an ``intensity_max`` is given: :func:`scale_intensity`
divides by the sensor's full scale (``data.intensity_max``: KITTI 1, nuScenes
and most sensors 255; 0 = no intensity, set to 0) and refuses a cloud with an
intensity above it, naming the key, so that 0-255 values never reach a model
trained on 0-1 ones unnoticed.
"""

from __future__ import annotations

import errno
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from parta2.errors import DataFormatError

__all__ = ["read_points", "read_bin", "read_npy", "frame_file_errors", "read_las", "scale_intensity", "check_point_array", "read_pcd",
           "write_pcd", "lzf_decompress", "SUPPORTED_SUFFIXES", "intensity_rule"]

SUPPORTED_SUFFIXES = (".bin", ".npy", ".pcd", ".las", ".laz")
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


_DIMS_HINT = "data.point_dims / --point-dims"
_INTENSITY_HINT = "data.intensity_max / --intensity-max"


def read_bin(path: str | Path, point_dims: int | None = None,
             allow_nonfinite: bool = True) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` of a ``.bin`` of float32 records (module doc).

    Args:
        point_dims: values per point (>= 3; a 3-value file gets intensity 0). ``None``:
            4, with the two checks of the module doc (size, negative 4th values).
        allow_nonfinite: drop rows with a NaN/inf coordinate with a ``UserWarning``
            (default); ``False``: such rows are an error.
    Raises:
        DataFormatError: naming the file and ``data.point_dims`` / ``--point-dims``.
    """
    path = Path(path)
    raw = path.read_bytes()
    dims = 4 if point_dims is None else int(point_dims)
    if dims < 3:
        raise DataFormatError(f"{path}: point_dims must be >= 3 (x, y, z first), got {dims}")
    if len(raw) % (4 * dims):
        fits = [d for d in range(3, 9) if d != dims and len(raw) % (4 * d) == 0]
        given = (f"{dims} float32 per point ({_DIMS_HINT} {dims})" if point_dims is not None
                 else f"4 float32 per point, the KITTI layout; {_DIMS_HINT} not given")
        hint = (f"; its size is a whole number of {' or '.join(map(str, fits))}-value records:"
                f" give the sensor's value count with {_DIMS_HINT} (nuScenes .pcd.bin: 5)"
                if fits else f"; the file is truncated, or give the value count with {_DIMS_HINT}")
        raise DataFormatError(f"{path}: size {len(raw)} bytes is not a multiple of "
                              f"{4 * dims} ({given}){hint}")
    table = np.frombuffer(raw, dtype="<f4").reshape(-1, dims)
    pts = np.zeros((len(table), 4), np.float32)
    pts[:, :min(dims, 4)] = table[:, :4]
    if point_dims is None and len(pts):
        negative = pts[:, 3] < 0
        if negative.any():
            raise DataFormatError(
                f"{path}: {int(negative.sum())} of {len(pts)} points have a negative 4th value "
                "when read as KITTI's 4 float32 (x y z intensity) per point: not intensities. "
                f"The file likely has more values per point (nuScenes .pcd.bin: 5, x y z "
                f"intensity ring): give the count with {_DIMS_HINT}")
    if not allow_nonfinite:
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            raise DataFormatError(f"{path}: {int(bad.sum())} of {len(pts)} points have NaN/inf "
                                  "values")
    return _finite_rows(pts, path, warn=True) if len(pts) else pts


@contextmanager
def frame_file_errors(where: str):
    """Re-raise a bad or missing file met while reading one frame as a
    :class:`DataFormatError` prefixed with ``where`` (the frame and its dataset)."""
    try:
        yield
    except DataFormatError as exc:
        raise DataFormatError(f"{where}: {exc}") from exc
    except FileNotFoundError as exc:
        raise DataFormatError(f"{where}: missing file {exc.filename or exc}") from exc


def read_npy(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` of an (N, C >= 3) real ``.npy`` array (module doc),
    non-finite rows kept (the caller's rule drops or refuses them).

    Raises:
        DataFormatError: not a readable array, or not an (N, C >= 3) real one.
    """
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise DataFormatError(f"{path}: not a readable .npy array ({exc})") from exc
    check_point_array(arr, str(path))
    pts = np.zeros((arr.shape[0], 4), np.float32)
    pts[:, : min(4, arr.shape[1])] = arr[:, :4]
    return pts


def intensity_rule(intensity_max: float) -> str:
    """The intensity rule in words, for summaries and reports."""
    if intensity_max == 0:
        return "intensity: none (data.intensity_max 0: every intensity set to 0)"
    if intensity_max == 1:
        return "intensity: KITTI scale 0-1, used as read (data.intensity_max 1)"
    return (f"intensity: sensor scale 0-{intensity_max:g}, divided by {intensity_max:g} "
            f"(data.intensity_max {intensity_max:g})")


def scale_intensity(points: np.ndarray, intensity_max: float, where: str) -> np.ndarray:
    """(N, 4) points with the intensity divided by ``intensity_max`` (0: set to 0), in place.

    Raises:
        DataFormatError: an intensity above ``intensity_max`` (or negative), naming
            ``where`` and ``data.intensity_max`` / ``--intensity-max``.
    """
    if intensity_max == 0 or len(points) == 0:
        points[:, 3] = 0.0
        return points
    inten = points[:, 3]
    hi, lo = float(inten.max()), float(inten.min())
    if hi > intensity_max * (1 + 1e-6) or lo < 0:
        scale = "the KITTI scale 0-1" if intensity_max == 1 else f"0-{intensity_max:g}"
        suggest = 255 if hi <= 255 else (65535 if hi <= 65535 else None)
        fix = (f"for a 0-{suggest} sensor set {_INTENSITY_HINT} {suggest}" if suggest else
               f"set {_INTENSITY_HINT} to the sensor's full scale")
        raise DataFormatError(
            f"{where}: intensities span {lo:g} to {hi:g}, outside data.intensity_max "
            f"{intensity_max:g} ({scale}); {fix}, or 0 to ignore the intensity")
    if intensity_max != 1:
        points[:, 3] = inten / np.float32(intensity_max)
    return points


def read_points(path: str | Path, point_dims: int | None = None,
                intensity_max: float | None = None) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` from a ``.bin``, ``.npy`` or ``.pcd`` file.

    Args:
        point_dims: values per point of a ``.bin`` (:func:`read_bin`); other formats
            say it themselves.
        intensity_max: :func:`scale_intensity` with it; ``None``: intensities as read.
    Raises:
        DataFormatError: unknown suffix, or a malformed file (the message names it).
        FileNotFoundError: no such file.
    """
    pts = _read_points(Path(path), point_dims)
    if intensity_max is not None:
        pts = scale_intensity(pts, intensity_max, str(path))
    return pts


def _read_points(path: Path, point_dims: int | None) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "no such point-cloud file", str(path))
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_bin(path, point_dims)
    if suffix == ".npy":
        return _finite_rows(read_npy(path), path, warn=True)
    if suffix == ".pcd":
        return read_pcd(path)
    if suffix in (".las", ".laz"):
        return read_las(path)
    raise DataFormatError(f"{path}: unsupported point-cloud format {suffix!r} "
                          f"(expected one of {', '.join(SUPPORTED_SUFFIXES)})")


def read_las(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` of a LAS / LAZ file (needs ``laspy``).

    Raises:
        DataFormatError: ``laspy`` (or its LAZ backend) missing, or an unreadable file.
    """
    path = Path(path)
    try:
        import laspy
    except ImportError as exc:
        raise DataFormatError(f"{path}: reading .las/.laz needs the optional laspy package: "
                              "pip install 'parta2[las]'") from exc
    try:
        las = laspy.read(path)
    except Exception as exc:  # noqa: BLE001 - laspy raises several kinds for a bad file
        hint = " (.laz needs a LAZ backend: pip install 'laspy[lazrs]')" if (
            path.suffix.lower() == ".laz" and "backend" in str(exc).lower()) else ""
        raise DataFormatError(f"{path}: not a readable LAS/LAZ file ({exc}){hint}") from exc
    n = len(las.points)
    pts = np.zeros((n, 4), np.float32)
    pts[:, 0], pts[:, 1], pts[:, 2] = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    if "intensity" in set(las.point_format.dimension_names):
        pts[:, 3] = np.asarray(las.intensity, dtype=np.float32)
    return _finite_rows(pts, path, warn=False)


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
