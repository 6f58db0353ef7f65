"""parta2.geometry — box geometry on torch tensors (CPU and CUDA, float32/float64).

The LiDAR box is (N, 7) ``x, y, z, dx, dy, dz, heading``: geometric centre,
length along the heading, width, height, yaw CCW from +x in radians
(DESIGN.md §2; drawn in ``parta2.structures``).

- ``boxes``: :func:`limit_period`, :func:`rotate_points_z`, the box frame
  (:func:`points_to_box_frame`, :func:`box_frame_to_points`), :func:`boxes_to_corners`,
  KITTI camera <-> LiDAR box conversions, :func:`enlarge_boxes`.
- ``iou``: exact rotated BEV / 3D IoU (pairwise and aligned), axis-aligned BEV IoU.
- ``nms``: rotated BEV NMS, class-aware NMS.
- ``points_in_boxes``: point -> first containing box, (M, N) membership mask, and
  :func:`box_candidates`, the candidate search behind them and RoI-aware pooling.
- ``coders``: residual anchor coder, bin-based point coder, part-location targets.
"""

from parta2.geometry.boxes import (
    box_frame_to_points,
    boxes_camera_to_lidar,
    boxes_lidar_to_camera,
    boxes_to_bev_corners,
    boxes_to_corners,
    enlarge_boxes,
    limit_period,
    points_to_box_frame,
    rotate_points_z,
)
from parta2.geometry.coders import (
    PART_FRAMES,
    BinCoder,
    BinPredictions,
    BinTargets,
    ResidualCoder,
    add_sin_difference,
    axis_flipped,
    direction_targets,
    part_location_targets,
)
from parta2.geometry.iou import (
    intersection_bev,
    iou_3d,
    iou_3d_aligned,
    iou_bev,
    iou_bev_aligned,
    iou_bev_axis_aligned,
)
from parta2.geometry.nms import nms_bev, nms_bev_multiclass
from parta2.geometry.points_in_boxes import (
    POINT_IN_BOX_EPS,
    box_candidates,
    points_in_boxes,
    points_in_boxes_mask,
    points_in_boxes_pairs,
)

__all__ = [
    "limit_period",
    "rotate_points_z",
    "points_to_box_frame",
    "box_frame_to_points",
    "boxes_to_corners",
    "boxes_to_bev_corners",
    "boxes_camera_to_lidar",
    "boxes_lidar_to_camera",
    "enlarge_boxes",
    "iou_bev",
    "iou_3d",
    "iou_bev_aligned",
    "iou_3d_aligned",
    "iou_bev_axis_aligned",
    "intersection_bev",
    "nms_bev",
    "nms_bev_multiclass",
    "points_in_boxes",
    "points_in_boxes_mask",
    "points_in_boxes_pairs",
    "box_candidates",
    "POINT_IN_BOX_EPS",
    "ResidualCoder",
    "add_sin_difference",
    "direction_targets",
    "BinCoder",
    "BinTargets",
    "BinPredictions",
    "part_location_targets",
    "PART_FRAMES",
    "axis_flipped",
]
