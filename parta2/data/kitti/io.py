"""KITTI files: point clouds, label/result files, split files, image sizes.

Every reader validates its input and raises :class:`~parta2.errors.DataFormatError`
naming the file (and the 1-based line for text files) when it is malformed; a
missing file raises :class:`FileNotFoundError`. Writers create parent folders.

Formats (``shared/specs/kitti-eval.md`` §1):

- ``velodyne/NNNNNN.bin``: little-endian float32, N x 4 ``x, y, z, reflectance``
  in the LiDAR frame (x forward, y left, z up).
- ``label_2/NNNNNN.txt`` (15 fields) and result files (16, score last)::

      type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

  ``location`` is the bottom-face centre in the rectified camera frame (x right,
  y down, z forward); ``rotation_y`` is the yaw about the camera y axis.
- ``ImageSets/*.txt``: one frame id per line.
"""

from __future__ import annotations

import math
import re
import struct
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parta2.errors import DataFormatError

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "KittiObject",
    "read_velodyne",
    "write_velodyne",
    "parse_label_line",
    "read_label",
    "read_label_arrays",
    "write_label",
    "format_label_line",
    "read_split",
    "write_split",
    "image_size",
]

DEFAULT_IMAGE_SIZE = (375, 1242)
"""(height, width) of a KITTI image_2 picture, used when the PNG is absent (DESIGN §7)."""

# A decimal number as C's fscanf("%lf") reads it in practice (no '_' digit groups,
# no unicode digits, which Python's float() would otherwise accept).
_NUM = r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_FLOAT_RE = re.compile(_NUM)
_NUMS_RE = re.compile(rf"{_NUM}(?: {_NUM})*")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- velodyne


def read_velodyne(path: str | Path, allow_nonfinite: bool = False) -> np.ndarray:
    """Read a KITTI ``.bin`` point cloud.

    Args:
        path: the file (little-endian float32, 4 values per point).
        allow_nonfinite: rows with a NaN/inf value are an error by default
            (the message names the file and the row count). With ``True`` they
            are dropped and a :class:`UserWarning` reports how many.

    Returns:
        (N, 4) float32 ``x, y, z, reflectance`` in the LiDAR frame.

    Raises:
        DataFormatError: the size is not a multiple of 16 bytes, or non-finite rows.
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) % 16:
        raise DataFormatError(
            f"{path}: size {len(raw)} bytes is not a multiple of 16 "
            "(4 float32 per point); the file is truncated or not a KITTI point cloud"
        )
    points = np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32)
    bad = ~np.isfinite(points).all(axis=1)
    n_bad = int(bad.sum())
    if n_bad:
        if not allow_nonfinite:
            raise DataFormatError(
                f"{path}: {n_bad} of {len(points)} points have NaN/inf values "
                "(read_velodyne(..., allow_nonfinite=True) drops them)"
            )
        warnings.warn(f"{path}: dropped {n_bad} points with NaN/inf values", stacklevel=2)
        points = points[~bad]
    return points


def write_velodyne(path: str | Path, points) -> None:
    """Write (N, 4) points (numpy or torch, any real dtype) as little-endian float32."""
    arr = _to_numpy(points)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"write_velodyne: points must be (N, 4), got {tuple(arr.shape)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(np.ascontiguousarray(arr, dtype="<f4").tobytes())


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x)


# --------------------------------------------------------------------------- labels


@dataclass(eq=False)
class KittiObject:
    """One line of a KITTI label (ground truth) or result (detection) file.

    Attributes:
        type: class name (``Car``, ``Van``, ``Truck``, ``Pedestrian``,
            ``Person_sitting``, ``Cyclist``, ``Tram``, ``Misc``, ``DontCare`` or any
            other token; the evaluator compares names case-insensitively).
        truncated: 0..1 (−1 for DontCare / unknown).
        occluded: 0 visible, 1 partly, 2 largely occluded, 3 unknown (−1 DontCare).
        alpha: observation angle, radians in [−π, π] (−10 if unknown).
        bbox: (4,) float64 ``x1, y1, x2, y2``, 0-based pixels of image_2.
        dimensions: (3,) float64 ``h, w, l`` in metres (KITTI order).
        location: (3,) float64 bottom-face centre ``x, y, z`` in the rectified
            camera frame (x right, y down, z forward), metres.
        rotation_y: yaw about the camera y axis, radians; 0 faces +x.
        score: detection confidence (result files), ``None`` for ground truth.
    """

    type: str
    truncated: float = 0.0
    occluded: int = 0
    alpha: float = -10.0
    bbox: np.ndarray = None  # type: ignore[assignment]
    dimensions: np.ndarray = None  # type: ignore[assignment]
    location: np.ndarray = None  # type: ignore[assignment]
    rotation_y: float = -10.0
    score: float | None = None

    def __post_init__(self) -> None:
        self.bbox = _vec(self.bbox, 4, (0.0, 0.0, 0.0, 0.0), "bbox")
        self.dimensions = _vec(self.dimensions, 3, (-1.0, -1.0, -1.0), "dimensions")
        self.location = _vec(self.location, 3, (-1000.0, -1000.0, -1000.0), "location")
        self.truncated = float(self.truncated)
        self.occluded = int(self.occluded)
        self.alpha = float(self.alpha)
        self.rotation_y = float(self.rotation_y)
        if self.score is not None:
            self.score = float(self.score)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KittiObject):
            return NotImplemented
        return (
            self.type == other.type
            and self.truncated == other.truncated
            and self.occluded == other.occluded
            and self.alpha == other.alpha
            and np.array_equal(self.bbox, other.bbox)
            and np.array_equal(self.dimensions, other.dimensions)
            and np.array_equal(self.location, other.location)
            and self.rotation_y == other.rotation_y
            and self.score == other.score
        )

    @property
    def height_px(self) -> float:
        """2D box height ``y2 - y1`` in pixels (the KITTI difficulty test uses it)."""
        return float(self.bbox[3] - self.bbox[1])


def _vec(value, n: int, default: tuple, name: str) -> np.ndarray:
    arr = np.array(default if value is None else _to_numpy(value), dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"KittiObject.{name} must have {n} values, got {arr.size}")
    return arr


def _float(tok: str, what: str, where: str) -> float:
    if not _FLOAT_RE.fullmatch(tok):
        raise DataFormatError(f"{where}: {what} is not a number: {tok!r}")
    value = float(tok)
    if not np.isfinite(value):
        raise DataFormatError(f"{where}: {what} is out of range: {tok!r}")
    return value


_FIELD_NAMES = (
    "truncated", "occluded", "alpha", "bbox x1", "bbox y1", "bbox x2", "bbox y2",
    "height", "width", "length", "location x", "location y", "location z", "rotation_y",
    "score",
)


def parse_label_line(line: str, where: str = "<label>", with_score: bool | None = None):
    """Parse one label/result line into a :class:`KittiObject`.

    Args:
        line: the text, whitespace separated (15 fields, or 16 with a score).
        where: ``"path:line"`` for error messages.
        with_score: ``None`` accepts 15 or 16 fields, ``True`` requires 16
            (result files), ``False`` requires 15.

    Raises:
        DataFormatError: ``"{where}: reason"`` for a wrong field count, a
            non-numeric or non-finite value, or a non-integer occlusion.
    """
    toks = line.split()
    allowed = {None: (15, 16), True: (16,), False: (15,)}[with_score]
    if len(toks) not in allowed:
        want = " or ".join(str(n) for n in allowed)
        raise DataFormatError(f"{where}: expected {want} fields, got {len(toks)}")
    vals = [_float(t, name, where) for t, name in zip(toks[1:], _FIELD_NAMES)]
    if vals[1] != int(vals[1]):
        raise DataFormatError(f"{where}: occluded must be an integer, got {toks[2]!r}")
    return KittiObject(
        type=toks[0],
        truncated=vals[0],
        occluded=int(vals[1]),
        alpha=vals[2],
        bbox=np.array(vals[3:7]),
        dimensions=np.array(vals[7:10]),
        location=np.array(vals[10:13]),
        rotation_y=vals[13],
        score=vals[14] if len(vals) == 15 else None,
    )


def read_label_arrays(path: str | Path, with_score: bool | None = None):
    """Read a label/result file into arrays (fast path of :func:`read_label`).

    Returns:
        ``(types, values)``: list of N type strings and (N, 15) float64 columns
        ``truncated, occluded, alpha, x1, y1, x2, y2, h, w, l, x, y, z, rotation_y,
        score`` (score NaN on 15-field lines).

    Raises:
        DataFormatError: as :func:`read_label`.
    """
    path = Path(path)
    types: list[str] = []
    rows: list[list[float]] = []
    for lineno, bline in enumerate(path.read_bytes().splitlines(), start=1):
        try:
            line = bline.decode("utf-8")
        except UnicodeDecodeError:
            raise DataFormatError(f"{path}:{lineno}: not UTF-8 text") from None
        toks = line.split()
        if not toks:
            continue
        n = len(toks)
        if (n == 16 and with_score is not False) or (n == 15 and not with_score):
            if _NUMS_RE.fullmatch(" ".join(toks[1:])):
                vals = [float(t) for t in toks[1:]]
                if n == 15:
                    vals.append(float("nan"))
                if math.isfinite(sum(vals[:14])) and vals[1] == int(vals[1]) and (
                        n == 15 or math.isfinite(vals[14])):
                    types.append(toks[0])
                    rows.append(vals)
                    continue
        # slow path: raises the precise error (or accepts e.g. values whose sum overflows)
        obj = parse_label_line(line, f"{path}:{lineno}", with_score)
        types.append(obj.type)
        rows.append(_object_values(obj))
    values = np.array(rows, dtype=np.float64).reshape(-1, 15)
    return types, values


def _object_values(obj: KittiObject) -> list[float]:
    score = float("nan") if obj.score is None else obj.score
    return [obj.truncated, float(obj.occluded), obj.alpha, *obj.bbox, *obj.dimensions,
            *obj.location, obj.rotation_y, score]


def read_label(path: str | Path, with_score: bool | None = None) -> list[KittiObject]:
    """Read a KITTI label or result file (blank lines are skipped).

    Args:
        path: the ``.txt`` file.
        with_score: see :func:`parse_label_line` (``True`` for result files).

    Returns:
        The objects in file order (DontCare included).

    Raises:
        DataFormatError: ``"path:line: reason"`` on the first malformed line.
    """
    types, values = read_label_arrays(path, with_score)
    return [
        KittiObject(
            type=t, truncated=v[0], occluded=int(v[1]), alpha=v[2], bbox=v[3:7],
            dimensions=v[7:10], location=v[10:13], rotation_y=v[13],
            score=None if math.isnan(v[14]) else v[14],
        )
        for t, v in zip(types, values)
    ]


def _fmt(x: float, precision: int | None) -> str:
    if precision is None:  # shortest text that reads back to the same float64
        return np.format_float_positional(float(x), unique=True, trim="-")
    return f"{float(x):.{precision}f}"


def format_label_line(obj: KittiObject, precision: int | None = None) -> str:
    """One KITTI line (no newline) for ``obj``; 16 fields if it has a score.

    ``precision=None`` writes each float in its shortest exact form (a
    round-trip through :func:`read_label` is lossless); an int such as 2
    writes ``%.2f`` like the KITTI devkit.
    """
    if not obj.type or any(c.isspace() for c in obj.type):
        raise ValueError(f"KittiObject.type must be one non-empty token, got {obj.type!r}")
    floats = [obj.truncated, obj.alpha, *obj.bbox, *obj.dimensions, *obj.location, obj.rotation_y]
    if obj.score is not None:
        floats.append(obj.score)
    if not np.isfinite(floats).all():
        raise ValueError(f"KittiObject {obj.type} has a NaN/inf field: {obj}")
    f = [_fmt(v, precision) for v in floats]
    return " ".join([obj.type, f[0], str(int(obj.occluded)), *f[1:]])


def write_label(path: str | Path, objects: Iterable[KittiObject], precision: int | None = None):
    """Write ``objects`` as a KITTI label/result file (see :func:`format_label_line`)."""
    lines = [format_label_line(o, precision) + "\n" for o in objects]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines))


# --------------------------------------------------------------------------- splits, images


def read_split(path: str | Path) -> list[str]:
    """Frame ids of an ``ImageSets/*.txt`` file, in file order (blank lines skipped).

    Raises:
        DataFormatError: ``"path:line: reason"`` for a line with more than one token,
            or non-UTF-8 text.
    """
    path = Path(path)
    ids = []
    for lineno, bline in enumerate(path.read_bytes().splitlines(), start=1):
        try:
            toks = bline.decode("utf-8").split()
        except UnicodeDecodeError:
            raise DataFormatError(f"{path}:{lineno}: not UTF-8 text") from None
        if len(toks) > 1:
            raise DataFormatError(f"{path}:{lineno}: expected one frame id, got {len(toks)} tokens")
        ids.extend(toks)
    return ids


def write_split(path: str | Path, ids: Sequence[str]) -> None:
    """Write frame ids one per line."""
    for i in ids:
        if not i or any(c.isspace() for c in str(i)):
            raise ValueError(f"write_split: bad frame id {i!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{i}\n" for i in ids))


def image_size(root: str | Path, frame_id: str) -> tuple[int, int]:
    """(height, width) of ``root/image_2/<frame_id>.png`` from its PNG header.

    ``root`` is the split folder holding ``image_2`` (e.g. ``ROOT/training``).
    Without that file the KITTI default ``(375, 1242)`` is returned.

    Raises:
        DataFormatError: the file exists but is not a PNG.
    """
    path = Path(root) / "image_2" / f"{frame_id}.png"
    if not path.is_file():
        return DEFAULT_IMAGE_SIZE
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DataFormatError(f"{path}: not a PNG file (bad header)")
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)
