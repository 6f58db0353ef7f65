"""KITTI calibration (``calib/NNNNNN.txt``) and the projections it defines.

Frames (``shared/specs/kitti-eval.md`` §1):

- LiDAR (velodyne): x forward, y left, z up.
- rectified camera ("rect"): x right, y down, z forward; KITTI labels live here.
- image_2: pixels (u right, v down), through ``P2``.

``rect = R0_rect · Tr_velo_to_cam · [lidar; 1]`` and ``[u·d, v·d, d] = P2 · [rect; 1]``
(R0 and Tr padded to 4 x 4). Every projection takes numpy arrays or torch tensors
of shape (..., 3) and returns the same kind; torch results keep the input's
device and (floating) dtype, numpy results are float64 unless the input was
float32.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parta2.errors import DataFormatError

__all__ = ["Calibration", "read_calib", "write_calib"]

# key in the file -> (attribute, shape); aliases used by the KITTI tracking/raw sets.
_KEYS = {
    "P0": ("P0", (3, 4)),
    "P1": ("P1", (3, 4)),
    "P2": ("P2", (3, 4)),
    "P3": ("P3", (3, 4)),
    "R0_rect": ("R0_rect", (3, 3)),
    "R_rect": ("R0_rect", (3, 3)),
    "Tr_velo_to_cam": ("Tr_velo_to_cam", (3, 4)),
    "Tr_velo_cam": ("Tr_velo_to_cam", (3, 4)),
    "Tr_imu_to_velo": ("Tr_imu_to_velo", (3, 4)),
    "Tr_imu_velo": ("Tr_imu_to_velo", (3, 4)),
}
_REQUIRED = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam")


def _pad4(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(eq=False)
class Calibration:
    """The matrices of one KITTI calib file (float64 numpy, row-major as in the file).

    Attributes:
        P0, P1, P2, P3: (3, 4) camera projection matrices (rect -> pixels); P2 is
            the left colour camera (image_2) used by every projection below.
        R0_rect: (3, 3) rectifying rotation of camera 0.
        Tr_velo_to_cam: (3, 4) LiDAR -> (unrectified) camera 0.
        Tr_imu_to_velo: (3, 4) IMU -> LiDAR, or ``None`` if the file has none.
    """

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None
    _lidar_to_rect: np.ndarray = field(init=False, repr=False)
    _rect_to_lidar: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
            value = getattr(self, name)
            if value is None and name == "Tr_imu_to_velo":
                continue
            shape = (3, 3) if name == "R0_rect" else (3, 4)
            arr = np.array(value, dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"Calibration.{name} must be {shape}, got {arr.shape}")
            setattr(self, name, arr)
        self._lidar_to_rect = _pad4(self.R0_rect) @ _pad4(self.Tr_velo_to_cam)  # (4, 4)
        self._rect_to_lidar = np.linalg.inv(self._lidar_to_rect)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Calibration):
            return NotImplemented
        names = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam")
        same = all(np.array_equal(getattr(self, n), getattr(other, n)) for n in names)
        a, b = self.Tr_imu_to_velo, other.Tr_imu_to_velo
        return same and ((a is None and b is None) or (
            a is not None and b is not None and np.array_equal(a, b)))

    @classmethod
    def typical(cls, focal: float = 721.5377, cx: float = 609.5593, cy: float = 172.854,
                velo_to_cam: tuple[float, float, float] = (0.0, -0.08, -0.27)) -> Calibration:
        """An idealised KITTI-like calibration (for synthetic data and tests).

        R0_rect = I; the LiDAR axes map exactly onto the camera's (cam x = −y_lidar,
        cam y = −z_lidar, cam z = x_lidar) then shift by ``velo_to_cam`` metres;
        P0..P3 share the pinhole intrinsics (KITTI's usual 721.5 px focal length),
        with KITTI's stereo offsets (P2 at +0.06 m, P1 at −0.54 m, P3 at −0.47 m).
        """
        K = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])

        def proj(offset_x: float) -> np.ndarray:
            return np.hstack([K, K @ np.array([[offset_x], [0.0], [0.0]])])

        tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
        tr[:, 3] = velo_to_cam
        return cls(P0=proj(0.0), P1=proj(-0.54), P2=proj(0.06), P3=proj(-0.47),
                   R0_rect=np.eye(3), Tr_velo_to_cam=tr)

    # ----------------------------------------------------------------- projections

    def lidar_to_rect(self, pts):
        """(..., 3) LiDAR points -> (..., 3) rectified camera points (same kind as input)."""
        return _affine(self._lidar_to_rect, pts)

    def rect_to_lidar(self, pts):
        """(..., 3) rectified camera points -> (..., 3) LiDAR points (same kind as input)."""
        return _affine(self._rect_to_lidar, pts)

    def rect_to_image(self, pts):
        """Project rect points into image_2.

        Args:
            pts: (..., 3) rectified camera points, numpy or torch.

        Returns:
            ``(uv, depth)``: (..., 2) pixel coordinates and (...,) depth (the rect
            z plus P2's small z offset removed, as OpenPCDet's ``rect_to_img``).
            Points behind the camera still get a (meaningless) projection.
        """
        hom = _affine(self.P2, pts)  # (..., 3)
        depth = hom[..., 2] - self.P2[2, 3]
        return hom[..., :2] / hom[..., 2:3], depth

    def lidar_to_image(self, pts):
        """(..., 3) LiDAR points -> ``(uv (..., 2), depth (...,))`` in image_2."""
        return self.rect_to_image(self.lidar_to_rect(pts))

    def boxes_to_image(self, corners, image_size: tuple[int, int] | None = None):
        """2D boxes enclosing projected 3D corners.

        Args:
            corners: (N, 8, 3) box corners in the rect camera frame (any order).
            image_size: ``(height, width)``; if given, boxes are clipped to
                ``[0, width-1] x [0, height-1]`` as OpenPCDet does.

        Returns:
            (N, 4) ``x1, y1, x2, y2`` pixels, same kind as ``corners``.
        """
        uv, _ = self.rect_to_image(corners)  # (N, 8, 2)
        if hasattr(uv, "detach"):
            import torch

            boxes = torch.cat([uv.amin(dim=1), uv.amax(dim=1)], dim=1)
            if image_size is not None:
                h, w = image_size
                boxes[:, 0::2] = boxes[:, 0::2].clamp(0, w - 1)
                boxes[:, 1::2] = boxes[:, 1::2].clamp(0, h - 1)
            return boxes
        boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
        if image_size is not None:
            h, w = image_size
            boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w - 1)
            boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h - 1)
        return boxes


def _affine(m: np.ndarray, pts):
    """``pts (..., 3) -> (m[:, :3] @ p + m[:, 3])`` for numpy or torch, keeping the kind."""
    m = m[:3]  # a (4, 4) rigid transform's last row is [0, 0, 0, 1]
    if hasattr(pts, "detach"):
        import torch

        dtype = pts.dtype if pts.is_floating_point() else torch.float64
        work = torch.float64 if dtype in (torch.float16, torch.bfloat16) else dtype
        mt = torch.as_tensor(m, dtype=work, device=pts.device)
        if pts.shape[-1] != 3:
            raise ValueError(f"points must be (..., 3), got {tuple(pts.shape)}")
        out = pts.to(work) @ mt[:, :3].T + mt[:, 3]
        return out.to(dtype)
    arr = np.asarray(pts)
    if arr.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got {arr.shape}")
    out = arr.astype(np.float64) @ m[:, :3].T + m[:, 3]
    return out.astype(np.float32) if arr.dtype == np.float32 else out


def read_calib(path: str | Path) -> Calibration:
    """Read a KITTI ``calib/*.txt`` file.

    Lines are ``KEY: v1 v2 ...``; blank lines and unknown keys are skipped. Keys
    P0..P3, R0_rect and Tr_velo_to_cam are required (aliases ``R_rect``,
    ``Tr_velo_cam``, ``Tr_imu_velo`` of the KITTI raw/tracking sets accepted),
    Tr_imu_to_velo is optional.

    Raises:
        FileNotFoundError: no such file.
        DataFormatError: ``"path:line: reason"`` for a wrong value count or a
            non-number; ``"path: missing calibration keys ..."``.
    """
    path = Path(path)
    if not path.is_file():
        # errno + filename: callers (and the CLI) can name the path (exc.filename)
        raise FileNotFoundError(errno.ENOENT, "calibration file not found", str(path))
    found: dict[str, np.ndarray] = {}
    for lineno, bline in enumerate(path.read_bytes().splitlines(), start=1):
        where = f"{path}:{lineno}"
        try:
            line = bline.decode("utf-8").strip()
        except UnicodeDecodeError:
            raise DataFormatError(f"{where}: not UTF-8 text") from None
        if not line:
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataFormatError(f"{where}: expected 'KEY: values', got {line[:40]!r}")
        key = key.strip()
        if key not in _KEYS:
            continue
        name, shape = _KEYS[key]
        try:
            vals = np.array([float(t) for t in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataFormatError(f"{where}: {key} has a value that is not a number") from None
        if vals.size != shape[0] * shape[1]:
            raise DataFormatError(
                f"{where}: {key} needs {shape[0] * shape[1]} values, got {vals.size}")
        if not np.isfinite(vals).all():
            raise DataFormatError(f"{where}: {key} has NaN/inf values")
        found[name] = vals.reshape(shape)
    missing = [k for k in _REQUIRED if k not in found]
    if missing:
        raise DataFormatError(f"{path}: missing calibration keys: {', '.join(missing)}")
    try:
        return Calibration(**found)
    except np.linalg.LinAlgError:
        raise DataFormatError(f"{path}: R0_rect·Tr_velo_to_cam is not invertible") from None


def write_calib(path: str | Path, calib: Calibration) -> None:
    """Write ``calib`` in the KITTI text format (exact float64 round trip)."""
    def row(name: str, m: np.ndarray) -> str:
        vals = " ".join(np.format_float_scientific(v, unique=True) for v in m.reshape(-1))
        return f"{name}: {vals}\n"

    text = "".join(row(n, getattr(calib, n)) for n in _REQUIRED)
    if calib.Tr_imu_to_velo is not None:
        text += row("Tr_imu_to_velo", calib.Tr_imu_to_velo)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
