"""One simulated frame in memory: scene -> LiDAR sweep -> KITTI labels.

``simulate_frame(seed, index)`` draws a random street scene and scans it;
``simulate_scene(scene, seed)`` scans a scene built by hand (tests place
objects with ``Scene.add``). A frame's randomness comes from one generator
seeded by ``(seed, index)`` alone, so frames are independent of each other and
of how many are generated, and the same arguments give the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from parta2.data.kitti import Calibration, KittiObject

from .calib import IMAGE_SIZE, kitti_calibration
from .labels import FrameLabels, make_labels
from .layout import random_scene
from .lidar import Lidar, LidarConfig, Scan
from .scene import Scene

_FRAME_STREAM = 0x5EED  # distinguishes frame generators from other streams of one seed
# A frame with fewer labels is redrawn (from the same generator, so still deterministic).
MIN_LABELS, MAX_SCENE_TRIES = 5, 4


@dataclass
class SimFrame:
    """A simulated frame.

    Attributes:
        points: (N,4) float32 x, y, z, intensity (LiDAR frame, full 360 deg sweep).
        objects: KITTI labels (labelled targets first, then DontCare), exactly
            what the label file holds.
        calib: the frame's calibration (KITTI 2011_09_26).
        boxes: (M,7) float64 exact LiDAR label boxes of the first M ``objects``
            (DESIGN §2 convention); the file's labels are these rounded to 4 decimals.
        num_points: (M,) returned points on each labelled object.
        occluded_fraction: (M,) share of its would-be rays blocked by other objects.
        point_owner: (N,) index into ``scene.objects`` of the object each point
            hit, -1 for the ground.
        scene: the world that was scanned; ``scan``: the raw sweep.
    """

    points: np.ndarray
    objects: list[KittiObject]
    calib: Calibration
    boxes: np.ndarray
    num_points: np.ndarray
    occluded_fraction: np.ndarray
    scene_index: np.ndarray
    point_owner: np.ndarray
    scene: Scene
    scan: Scan
    image_size: tuple[int, int] = IMAGE_SIZE

    @property
    def labelled(self) -> list[KittiObject]:
        """The labels that are not DontCare (aligned with ``boxes``)."""
        return self.objects[: self.boxes.shape[0]]


@lru_cache(maxsize=4)
def _lidar(config: LidarConfig) -> Lidar:
    return Lidar(config)


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame ``index`` of a dataset with ``seed`` (both >= 0)."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    return np.random.default_rng(np.random.SeedSequence([_FRAME_STREAM, seed, index]))


def simulate_scene(scene: Scene, seed: int | np.random.Generator = 0, beams: int = 64,
                   lidar: LidarConfig | None = None, min_visible_rays: int = 1) -> SimFrame:
    """Scan ``scene`` and label it. ``seed`` (or a generator) drives the sensor noise;
    targets reached by fewer than ``min_visible_rays`` unoccluded rays get no label
    (0: label hidden objects too; see ``labels``)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    config = lidar or LidarConfig(beams=beams)
    sensor = _lidar(config)
    prims = scene.primitives()
    scan = sensor.scan(prims, scene.ground, rng)
    calib = kitti_calibration()
    labels: FrameLabels = make_labels(scene, scan, prims, calib, sensor.num_rays,
                                      min_visible_rays=min_visible_rays)
    pp = scan.point_prim
    owner = np.where(pp >= 0, prims.owner[np.maximum(pp, 0)] if len(prims) else -1, -1)
    return SimFrame(points=scan.points, objects=labels.objects, calib=calib, boxes=labels.boxes,
                    num_points=labels.num_points, occluded_fraction=labels.occluded_fraction,
                    scene_index=labels.scene_index, point_owner=owner.astype(np.int64),
                    scene=scene, scan=scan)


def simulate_frame(seed: int = 0, index: int = 0, beams: int = 64,
                   lidar: LidarConfig | None = None,
                   label_range: tuple[float, float, float, float] | None = None) -> SimFrame:
    """Frame ``index`` of the dataset with ``seed``: a random street scene, scanned
    (redrawn if it has fewer than ``MIN_LABELS`` labelled objects), its labels
    restricted to ``label_range`` when given (:func:`restrict_labels`; the scene and its
    points do not depend on it)."""
    rng = frame_rng(seed, index)
    for _ in range(MAX_SCENE_TRIES):
        frame = simulate_scene(random_scene(rng), rng, beams=beams, lidar=lidar)
        if len(frame.labelled) >= MIN_LABELS:
            break
    return frame if label_range is None else restrict_labels(frame, label_range)


def check_label_range(label_range) -> tuple[float, float, float, float]:
    """``label_range`` as 4 floats (x_min, y_min, x_max, y_max); ValueError unless it has 4
    values with x_min < x_max and y_min < y_max."""
    values = tuple(float(v) for v in label_range)
    if len(values) != 4 or not (values[0] < values[2] and values[1] < values[3]):
        raise ValueError(f"label_range must be (x_min, y_min, x_max, y_max) with min < max, "
                         f"got {tuple(label_range)}")
    return values  # type: ignore[return-value]


def restrict_labels(frame: SimFrame, label_range: tuple[float, float, float, float]) -> SimFrame:
    """``frame`` with only the targets whose box centre lies in the BEV rectangle
    ``label_range`` = (x_min, y_min, x_max, y_max) (LiDAR frame, m; min inclusive, max
    exclusive) labelled; the others become ``DontCare`` regions (their 2D box kept).

    This is how a dataset is made for a detector of a smaller range than the labels'
    70 m: KITTI's labels end about where its detectors' range (70.4 m) ends, and a target
    whose centre lies outside a detector's range cannot be detected (no anchor or point
    there), so scoring it would measure the range, not the detector. The KITTI metric
    ignores detections inside ``DontCare`` regions, so one at the range border costs nothing.

    Raises:
        ValueError: a rectangle with x_min >= x_max or y_min >= y_max.
    """
    x0, y0, x1, y1 = check_label_range(label_range)
    m = frame.boxes.shape[0]
    c = frame.boxes[:, :2]
    keep = (c[:, 0] >= x0) & (c[:, 0] < x1) & (c[:, 1] >= y0) & (c[:, 1] < y1)
    targets, rest = frame.objects[:m], frame.objects[m:]
    dropped = [KittiObject(type="DontCare", truncated=-1.0, occluded=-1, bbox=o.bbox)
               for o, k in zip(targets, keep, strict=True) if not k]
    objects = [o for o, k in zip(targets, keep, strict=True) if k] + dropped + rest
    return replace(frame, objects=objects, boxes=frame.boxes[keep],
                   num_points=frame.num_points[keep],
                   occluded_fraction=frame.occluded_fraction[keep],
                   scene_index=frame.scene_index[keep])
