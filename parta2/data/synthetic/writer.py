"""Write simulated frames as a KITTI-layout dataset, or in the camera-free layout.

Layout (DESIGN §7)::

    OUT/training/velodyne/NNNNNN.bin   (N,4) float32 full 360 deg sweep
    OUT/training/label_2/NNNNNN.txt    KITTI labels (2D fields 2 decimals, 3D 4), DontCare last
    OUT/training/calib/NNNNNN.txt      KITTI 2011_09_26 calibration
    OUT/training/image_2/NNNNNN.png    optional: the sweep projected into camera 2
    OUT/ImageSets/train.txt, val.txt   frame ids (a seeded random split)

The camera-free layout (``layout="custom"``, ``parta2 synth --format custom``;
``parta2.data.custom``)::

    OUT/points/NNNNNN.npy              (N,4) float32, the points in the camera's field of view
                                       (where the labels are: a LiDAR-only dataset labels the
                                       objects of its whole cloud); or NNNNNN.bin of
                                       ``point_dims`` float32 per point (x y z intensity, then
                                       zeros), intensities times ``intensity_max``: a
                                       nuScenes-style sensor file (5, 255)
    OUT/labels/NNNNNN.txt              x y z dx dy dz heading class (LiDAR frame, geometric
                                       centre; the KITTI labels converted by
                                       ``objects_to_lidar_boxes``), every labelled type
                                       (Van, Truck, ...), no DontCare
    OUT/ImageSets/train.txt, val.txt

Output bytes depend only on (seed, frame count, val_fraction, beams, images):
each frame is simulated from its own ``(seed, index)`` generator, the split
from its own stream, and the PNG encoder is deterministic (no timestamps).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from parta2.data.kitti import write_calib, write_label, write_split, write_velodyne
from parta2.errors import ConfigError

from .simulate import SimFrame, check_label_range, simulate_frame

_SPLIT_STREAM = 0x5B17
IMAGE_MIN_DEPTH = 0.5  # m; points nearer the camera are not drawn
IMAGE_MAX_DEPTH = 80.0  # m; the end of the colour map


def split_ids(frames: int, val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Train and val frame ids: ``round(val_fraction * frames)`` random frames in val
    (at least one in each split when 0 < val_fraction < 1 and frames >= 2), sorted."""
    n_val = int(round(val_fraction * frames))
    if 0.0 < val_fraction < 1.0 and frames >= 2:
        n_val = min(max(n_val, 1), frames - 1)
    rng = np.random.default_rng(np.random.SeedSequence([_SPLIT_STREAM, seed]))
    perm = rng.permutation(frames)
    val = np.sort(perm[:n_val])
    train = np.sort(perm[n_val:])
    return [f"{i:06d}" for i in train], [f"{i:06d}" for i in val]


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an (H,W,3) uint8 image as PNG (8-bit RGB, no metadata, deterministic)."""
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(
            ">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))


def _colormap() -> np.ndarray:
    import matplotlib

    return (matplotlib.colormaps["turbo"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)


def _project(calib, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``calib.lidar_to_image`` written out elementwise: for (N,3) @ (3,3) products
    OpenBLAS's thread start-up costs more than the arithmetic on a busy machine."""
    c = calib
    lidar_to_rect = np.vstack([c.R0_rect @ c.Tr_velo_to_cam, [0.0, 0.0, 0.0, 1.0]])
    m = c.P2 @ lidar_to_rect  # (3,4) LiDAR -> homogeneous pixels
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    hom = [m[i, 0] * x + m[i, 1] * y + m[i, 2] * z + m[i, 3] for i in range(3)]
    return np.stack([hom[0] / hom[2], hom[1] / hom[2]], 1), hom[2] - c.P2[2, 3]


def render_image(frame: SimFrame) -> np.ndarray:
    """The sweep projected into camera 2: (H,W,3) uint8, colour = depth (near red,
    far blue, ``turbo`` map over 0.5-80 m), 2 x 3 px per point, nearer points on top."""
    h, w = frame.image_size
    img = np.zeros((h, w, 3), np.uint8)
    pts = frame.points[frame.points[:, 0] > 0, :3].astype(np.float64)
    uv, depth = _project(frame.calib, pts)
    keep = (depth > IMAGE_MIN_DEPTH) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (
        uv[:, 1] < h)
    uv, depth = uv[keep], depth[keep]
    order = np.argsort(-depth, kind="stable")  # far first, near painted over
    uv, depth = uv[order], depth[order]
    lut = _colormap()
    c = lut[255 - np.clip((depth - IMAGE_MIN_DEPTH) / (IMAGE_MAX_DEPTH - IMAGE_MIN_DEPTH) * 255,
                          0, 255).astype(np.int64)]
    u = uv[:, 0].astype(np.int64)
    v = uv[:, 1].astype(np.int64)
    for du in (0, 1):
        for dv in (-1, 0, 1):
            uu, vv = np.clip(u + du, 0, w - 1), np.clip(v + dv, 0, h - 1)
            img[vv, uu] = c
    return img


def write_frame(root: Path, frame_id: str, frame: SimFrame, images: bool) -> None:
    """Write one frame's velodyne, label, calib (and image) files under ``root/training``."""
    split = root / "training"
    write_velodyne(split / "velodyne" / f"{frame_id}.bin", frame.points)
    write_label(split / "label_2" / f"{frame_id}.txt", frame.objects)  # digits as rounded
    write_calib(split / "calib" / f"{frame_id}.txt", frame.calib)
    if images:
        path = split / "image_2" / f"{frame_id}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(png_bytes(render_image(frame)))


def write_custom_frame(root: Path, frame_id: str, frame: SimFrame,
                       point_dims: int | None = None, intensity_max: float = 1.0) -> int:
    """Write one frame in the camera-free layout (module doc); returns the points written."""
    from parta2.data.custom import write_lidar_label
    from parta2.data.kitti.frame import objects_to_lidar_boxes
    from parta2.data.pipeline import fov_mask

    pts = frame.points[fov_mask(frame.points, frame.calib, frame.image_size)]
    objects = [o for o in frame.objects if o.type != "DontCare"]
    write_lidar_label(root / "labels" / f"{frame_id}.txt",
                      objects_to_lidar_boxes(objects, frame.calib), [o.type for o in objects])
    (root / "points").mkdir(parents=True, exist_ok=True)
    if point_dims is None:
        np.save(root / "points" / f"{frame_id}.npy", pts.astype(np.float32))
    else:
        table = np.zeros((len(pts), point_dims), "<f4")
        table[:, :min(4, point_dims)] = pts[:, :min(4, point_dims)]
        if point_dims >= 4:
            table[:, 3] *= np.float32(intensity_max)
        (root / "points" / f"{frame_id}.bin").write_bytes(table.tobytes())
    return len(pts)


def generate_dataset(out: Path, frames: int, seed: int = 0, val_fraction: float = 0.5,
                     beams: int = 64, images: bool = False, progress: bool = True,
                     layout: str = "kitti", point_dims: int | None = None,
                     intensity_max: float = 1.0,
                     label_range: tuple[float, float, float, float] | None = None) -> dict:
    """Simulate ``frames`` frames and write them as a KITTI dataset under ``out`` (or in the
    camera-free layout, ``layout="custom"``: module doc).

    Args:
        point_dims, intensity_max: ``custom`` only: write ``.bin`` files of that many
            float32 per point with the intensities scaled to 0-``intensity_max``
            (default: ``.npy``, intensities 0-1).
        label_range: (x_min, y_min, x_max, y_max) LiDAR BEV rectangle: only targets
            centred in it are labelled, the others become ``DontCare``
            (``simulate.restrict_labels``; e.g. a detector's point cloud range). None:
            every target in view up to 70 m. The points do not depend on it.
    Returns a summary: frame count, total points, labelled objects per class.

    Raises:
        ConfigError: frames < 1, seed < 0, beams < 1, val_fraction outside [0, 1], an
            unknown layout, images or point_dims with the wrong layout, a label_range
            that is not 4 numbers with min < max.
    """
    if layout not in ("kitti", "custom"):
        raise ConfigError(f"synth: --format must be kitti or custom, got {layout!r}")
    if layout == "kitti" and (point_dims is not None or intensity_max != 1.0):
        raise ConfigError("synth: --point-dims / --intensity-max need --format custom "
                          "(KITTI velodyne files are 4 float32, intensity 0-1)")
    if layout == "custom" and images:
        raise ConfigError("synth: --images needs --format kitti (the camera-free layout has "
                          "no camera)")
    if point_dims is not None and point_dims < 4:
        raise ConfigError(f"synth: --point-dims must be >= 4, got {point_dims}")
    if not intensity_max > 0:
        raise ConfigError(f"synth: --intensity-max must be > 0, got {intensity_max}")
    if frames < 1:
        raise ConfigError(f"synth: --frames must be >= 1, got {frames}")
    if seed < 0:
        raise ConfigError(f"synth: --seed must be >= 0, got {seed}")
    if beams < 1:
        raise ConfigError(f"synth: --beams must be >= 1, got {beams}")
    if not 0.0 <= val_fraction <= 1.0:
        raise ConfigError(f"synth: --val-fraction must be in [0, 1], got {val_fraction}")
    if label_range is not None:
        try:
            label_range = check_label_range(label_range)
        except ValueError:
            raise ConfigError("synth: --label-range must be XMIN,YMIN,XMAX,YMAX with "
                              f"min < max, got {tuple(label_range)}") from None
    from tqdm import tqdm

    root = Path(out)
    train, val = split_ids(frames, val_fraction, seed)
    summary = {"frames": frames, "points": 0, "objects": {}}
    for index in tqdm(range(frames), desc="synth", unit="frame", disable=not progress):
        frame = simulate_frame(seed, index, beams=beams, label_range=label_range)
        if layout == "custom":
            summary["points"] += write_custom_frame(root, f"{index:06d}", frame, point_dims,
                                                    intensity_max)
        else:
            write_frame(root, f"{index:06d}", frame, images)
            summary["points"] += int(frame.points.shape[0])
        for obj in frame.objects:
            summary["objects"][obj.type] = summary["objects"].get(obj.type, 0) + 1
    write_split(root / "ImageSets" / "train.txt", train)
    write_split(root / "ImageSets" / "val.txt", val)
    return summary
