"""A simulated 64-beam LiDAR street world written as KITTI-format datasets.

- ``generate_dataset(out, frames, seed, val_fraction, beams, images, progress)``:
  the ``parta2 synth`` command (``writer``).
- ``simulate_frame(seed, index) -> SimFrame``: one frame in memory;
  ``simulate_scene(scene, seed)`` scans a hand-built ``Scene`` (``simulate``).
- Building blocks: ``primitives`` (boxes, cylinders, ellipsoids and their ray
  intersections), ``ground`` (sloped rough ground, straight or curved road,
  side streets, kerbs and markings), ``lidar`` (the HDL-64E ray caster),
  ``objects`` (cars of five body types, vans, trucks, pedestrians, cyclists,
  clutter; sizes from KITTI statistics), ``scene`` (placement without collisions),
  ``layout`` (random street scenes), ``labels`` (2D boxes, truncation,
  occlusion, alpha, DontCare), ``calib`` (KITTI 2011_09_26 calibration).
"""
# ruff: noqa: F401, I001  (re-exports: the package's public API)

from parta2.data.synthetic.calib import IMAGE_SIZE, kitti_calibration
from parta2.data.synthetic.ground import GroundModel
from parta2.data.synthetic.labels import difficulty, project_boxes
from parta2.data.synthetic.layout import random_scene
from parta2.data.synthetic.lidar import Lidar, LidarConfig, hdl64_elevations
from parta2.data.synthetic.objects import LABEL_MARGIN, TARGET_CLASSES
from parta2.data.synthetic.scene import Scene, SceneObject
from parta2.data.synthetic.simulate import SimFrame, frame_rng, simulate_frame, simulate_scene
from parta2.data.synthetic.writer import generate_dataset, render_image, split_ids

__all__ = [
    "generate_dataset", "simulate_frame", "simulate_scene", "SimFrame", "Scene", "SceneObject",
    "GroundModel", "Lidar", "LidarConfig", "hdl64_elevations", "random_scene", "frame_rng",
    "kitti_calibration", "IMAGE_SIZE", "difficulty", "project_boxes", "render_image",
    "split_ids", "LABEL_MARGIN", "TARGET_CLASSES",
]
