"""KITTI labels of a simulated frame: 2D boxes, truncation, occlusion, alpha, DontCare.

Definitions (documented here once; the tests check them):

- **Field of view.** An object is in view when its 3D box, clipped to the
  camera's near plane (rect z >= ``parta2.data.kitti.projection.NEAR_PLANE``), projects onto image_2
  (1242 x 375) with a non-empty overlap.
- **2D box** (``bbox``): the projection through P2 of the 3D box's 8 corners
  (plus, for a box crossing the near plane, the points where its 12 edges cross
  that plane), clipped to ``[0, W-1] x [0, H-1]``. (KITTI's boxes were drawn
  around the visible object in the image; the projected 3D box is a little
  larger.)
- **Truncation**: the fraction of the unclipped 2D box's area outside the
  image, ``1 - area(clipped) / area(unclipped)``, in [0, 1].
- **Occlusion**: every ray that would hit the object if it were alone in the
  world is a *would-be hit*; the occluded fraction is the share of them whose
  nearest hit belongs to another object (the ground does not occlude; the
  object's own parts — self-occlusion — do not count). Level 0 if the fraction
  is below ``OCC_PARTLY`` (10 %), 1 below ``OCC_LARGELY`` (50 %), else 2. An
  object no ray reaches gets 2.
- **alpha** = ``rotation_y - atan2(x, z)`` of the label's location, wrapped to
  [-pi, pi) (``parta2.data.kitti.frame``, the file boundary the result files use too).
- **Which objects get labels**: every target-class object (Car, Van, Truck,
  Pedestrian, Cyclist) in view whose location is at most ``LABEL_MAX_DEPTH``
  (70 m) in front of the camera and that at least ``min_visible_rays``
  unoccluded rays reach (default 1: KITTI's 3D boxes were fitted in the point
  cloud, so an object no ray sees has no label; heavily occluded ones do).
  ``min_visible_rays=0`` labels hidden objects too (occlusion 2), for tests
  of hand-built scenes. A target in view beyond that depth that the LiDAR sees
  becomes a ``DontCare`` region instead, as KITTI marks distant unlabelled
  objects. Labels come in scene order, DontCare lines last.
- Numbers: the image quantities (bbox, truncation) are rounded to 2 decimals
  as in KITTI's files; the 3D ones (dimensions, location, rotation_y, alpha)
  to 4, because 0.01 rad of rotation_y would move a truck's corners by 3 cm.
  Files are written with exactly these digits (``write_label(...,
  precision=None)``), so the in-memory objects equal what ``read_label``
  returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parta2.data.kitti.calibration import Calibration
from parta2.data.kitti.frame import kitti_difficulty, lidar_boxes_to_label_fields
from parta2.data.kitti.io import KittiObject
from parta2.data.kitti.projection import project_lidar_boxes

from .calib import IMAGE_SIZE
from .lidar import Scan
from .primitives import PrimitiveSet
from .scene import Scene

OCC_PARTLY, OCC_LARGELY = 0.10, 0.50  # occluded-fraction bounds of levels 0 / 1
LABEL_MAX_DEPTH = 70.0  # m; farther targets in view become DontCare
DECIMALS_2D, DECIMALS_3D = 2, 4


@dataclass
class Visibility:
    """Per target object (T,): would-be hits, unoccluded hits, returned points,
    occluded fraction and KITTI occlusion level."""

    would_be: np.ndarray
    visible: np.ndarray
    points: np.ndarray
    occluded_fraction: np.ndarray
    level: np.ndarray


def visibility(scan: Scan, prims: PrimitiveSet, owners: np.ndarray, num_rays: int) -> Visibility:
    """Occlusion statistics of the scene objects ``owners`` (T,) (see the module docstring)."""
    n_obj = int(prims.owner.max()) + 1 if len(prims) else 0
    slot = np.full(max(n_obj, 1), -1, np.int64)
    slot[owners] = np.arange(owners.size)
    T = owners.size
    hit_slot = slot[prims.owner[scan.hit_prim]] if scan.hit_prim.size else np.zeros(0, np.int64)
    m = hit_slot >= 0
    keys = np.unique(hit_slot[m] * num_rays + scan.hit_ray[m])
    would_be = np.bincount(keys // num_rays, minlength=T)[:T]
    w = scan.winner
    win_slot = slot[prims.owner[w[w >= 0]]]
    visible = np.bincount(win_slot[win_slot >= 0], minlength=T)[:T]
    pp = scan.point_prim
    pt_slot = slot[prims.owner[pp[pp >= 0]]]
    points = np.bincount(pt_slot[pt_slot >= 0], minlength=T)[:T]
    frac = np.where(would_be > 0, 1.0 - visible / np.maximum(would_be, 1), 1.0)
    level = np.where(frac < OCC_PARTLY, 0, np.where(frac < OCC_LARGELY, 1, 2))
    return Visibility(would_be, visible, points, frac, level)


def project_boxes(boxes: np.ndarray, calib: Calibration, image_size=IMAGE_SIZE):
    """2D boxes of LiDAR boxes (M,7): ``(unclipped (M,4), clipped (M,4), truncation (M,),
    in_view (M,) bool)`` (``parta2.data.kitti.projection``: clipped to the near plane)."""
    return tuple(project_lidar_boxes(boxes, calib, image_size))


def difficulty(obj: KittiObject) -> int:
    """KITTI difficulty of a GT label: 0 easy, 1 moderate, 2 hard, -1 none (spec §2)."""
    return int(kitti_difficulty(np.array([obj.height_px]), np.array([obj.occluded]),
                                np.array([obj.truncated]))[0])


@dataclass
class FrameLabels:
    """Labels of a frame. ``objects``: KITTI objects (labelled targets, then DontCare);
    for the M labelled targets (the first M objects): ``boxes`` (M,7) exact LiDAR label
    boxes, ``scene_index`` (M,), ``num_points`` (M,), ``occluded_fraction`` (M,)."""

    objects: list[KittiObject]
    boxes: np.ndarray
    scene_index: np.ndarray
    num_points: np.ndarray
    occluded_fraction: np.ndarray


def make_labels(scene: Scene, scan: Scan, prims: PrimitiveSet, calib: Calibration,
                num_rays: int, image_size=IMAGE_SIZE, min_visible_rays: int = 1) -> FrameLabels:
    """KITTI labels of a simulated frame (rules in the module docstring)."""
    owners = scene.target_indices()
    boxes = np.array([scene.objects[i].box for i in owners]).reshape(-1, 7)
    vis = visibility(scan, prims, owners, num_rays)
    _, bbox, trunc, in_view = project_boxes(boxes, calib, image_size)
    fields = lidar_boxes_to_label_fields(boxes, calib)
    loc = fields.location
    seen = vis.visible >= max(min_visible_rays, 0)
    labelled = in_view & (loc[:, 2] <= LABEL_MAX_DEPTH) & seen
    dontcare = in_view & (loc[:, 2] > LABEL_MAX_DEPTH) & (vis.visible > 0)
    r2 = lambda x: np.round(x, DECIMALS_2D)  # noqa: E731
    r4 = lambda x: np.round(x, DECIMALS_3D)  # noqa: E731
    objects = []
    for k in np.nonzero(labelled)[0]:
        objects.append(KittiObject(
            type=scene.objects[owners[k]].name, truncated=r2(trunc[k]), occluded=int(vis.level[k]),
            alpha=r4(fields.alpha[k]), bbox=r2(bbox[k]), dimensions=r4(fields.dimensions[k]),
            location=r4(loc[k]), rotation_y=r4(fields.rotation_y[k])))
    for k in np.nonzero(dontcare)[0]:
        objects.append(KittiObject(type="DontCare", truncated=-1.0, occluded=-1, bbox=r2(bbox[k])))
    return FrameLabels(objects, boxes[labelled], owners[labelled], vis.points[labelled],
                       vis.occluded_fraction[labelled])
