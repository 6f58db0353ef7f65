"""Box basics: angle wrapping, rotations, the box frame, corners, KITTI camera <-> LiDAR boxes.

The LiDAR box convention (DESIGN.md §2, drawn in ``parta2.structures``) is a
(N, 7) float tensor ``x, y, z, dx, dy, dz, heading``: (x, y, z) the geometric
centre in metres, dx the extent along the heading (length), dy the width, dz
the height, heading the yaw about +z, counter-clockwise from +x, in radians.

Shape shorthand: N boxes (or points), B batch, C extra point channels.

Every function takes and returns torch tensors; device and dtype follow the
inputs. :func:`points_to_box_frame` and :func:`box_frame_to_points` also take
numpy arrays (and then return them). The ``check_*`` helpers raise ``ValueError`` naming the function and
the argument, e.g. ``iou_3d: argument 'a' must be (N,7), got (3,6)``.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor

from parta2.capture import capturing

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
    "check_boxes",
    "check_points",
]


# --------------------------------------------------------------------------- validation


def check_boxes(boxes: Any, fn: str, name: str, allow_negative_size: bool = False) -> Tensor:
    """Validate an (N, 7) floating box tensor; return it unchanged.

    Raises ``ValueError`` ("<fn>: argument '<name>' ...") when ``boxes`` is not a
    tensor, not (N, 7), not floating point, has non-finite entries or (unless
    ``allow_negative_size``) a negative size.
    """
    if not isinstance(boxes, Tensor):
        raise ValueError(f"{fn}: argument '{name}' must be a torch.Tensor, got {type(boxes).__name__}")
    if boxes.dim() != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{fn}: argument '{name}' must be (N,7), got {_shape(boxes)}")
    if not boxes.is_floating_point():
        raise ValueError(f"{fn}: argument '{name}' must be a floating tensor, got {boxes.dtype}")
    if capturing():  # value checks are data-dependent branches
        return boxes
    if boxes.numel() and not bool(torch.isfinite(boxes).all()):
        raise ValueError(f"{fn}: argument '{name}' contains non-finite values (nan/inf)")
    if not allow_negative_size and boxes.numel() and bool((boxes[:, 3:6] < 0).any()):
        raise ValueError(f"{fn}: argument '{name}' has negative sizes (dx, dy, dz must be >= 0)")
    return boxes


def check_points(points: Any, fn: str, name: str, min_cols: int = 3) -> Tensor:
    """Validate an (N, >=min_cols) floating, finite point tensor; return it unchanged."""
    if not isinstance(points, Tensor):
        raise ValueError(f"{fn}: argument '{name}' must be a torch.Tensor, got {type(points).__name__}")
    if points.dim() != 2 or points.shape[1] < min_cols:
        want = f"(N,{min_cols})" if min_cols == 3 else f"(N,>={min_cols})"
        raise ValueError(f"{fn}: argument '{name}' must be {want}, got {_shape(points)}")
    if not points.is_floating_point():
        raise ValueError(f"{fn}: argument '{name}' must be a floating tensor, got {points.dtype}")
    if capturing():
        return points
    if points.numel() and not bool(torch.isfinite(points[:, :min_cols]).all()):
        raise ValueError(f"{fn}: argument '{name}' contains non-finite values (nan/inf)")
    return points


def _shape(t: Tensor) -> str:
    return "(" + ",".join(str(s) for s in t.shape) + ")"


# --------------------------------------------------------------------------- angles, rotation


def limit_period(x: Tensor | float, offset: float = 0.5, period: float = 2 * math.pi) -> Tensor:
    """Wrap angles into ``[-offset * period, (1 - offset) * period)``.

    ``x - floor(x / period + offset) * period``; ``offset=0.5`` gives
    ``[-pi, pi)`` for the default period, ``offset=0`` gives ``[0, period)``.
    Works element-wise on any shape; a Python float becomes a 0-d tensor.
    """
    x = torch.as_tensor(x)
    out = x - torch.floor(x / period + offset) * period
    # Rounding can land exactly on the open upper end; fold it back.
    upper = (1.0 - offset) * period
    return torch.where(out >= upper, out - period, out)


def rotate_points_z(points: Tensor, angle: Tensor | float) -> Tensor:
    """Rotate points counter-clockwise about +z (x, y rotated; z and extra channels kept).

    Args:
        points: (N, 3+C) with a scalar ``angle`` (float or 0-d tensor), or
            (B, N, 3+C) with ``angle`` scalar or (B,).
        angle: radians, CCW seen from +z.

    Returns:
        Tensor of ``points``'s shape, dtype and device:
        ``x' = x cos a - y sin a``, ``y' = x sin a + y cos a``.
    """
    fn = "rotate_points_z"
    if not isinstance(points, Tensor) or points.dim() not in (2, 3) or points.shape[-1] < 3:
        got = _shape(points) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{fn}: argument 'points' must be (N,3+C) or (B,N,3+C), got {got}")
    angle = torch.as_tensor(angle, dtype=points.dtype, device=points.device)
    if angle.dim() == 0:
        c, s = torch.cos(angle), torch.sin(angle)
    elif points.dim() == 3 and angle.shape == (points.shape[0],):
        c, s = torch.cos(angle).view(-1, 1), torch.sin(angle).view(-1, 1)  # (B, 1)
    else:
        raise ValueError(
            f"{fn}: argument 'angle' must be a scalar or (B,) for points (B,N,3+C), "
            f"got {_shape(angle)} for points {_shape(points)}"
        )
    x, y = points[..., 0], points[..., 1]
    out = points.clone()
    out[..., 0] = x * c - y * s
    out[..., 1] = x * s + y * c
    return out


# --------------------------------------------------------------------------- box frame

# The box frame of a LiDAR box: origin at its centre, x' along the heading (dx),
# y' along dy (to the left), z' = +z. Written once here, in one operation order
# (the order every caller's results were made with: changing it, e.g. to a
# matmul, changes their last bits):
#
#     d = p - centre;  x' = d_x cos h + d_y sin h;  y' = d_y cos h - d_x sin h;  z' = d_z
#     p = (x' cos h - y' sin h + c_x,  x' sin h + y' cos h + c_y,  z' + c_z)
#
# numpy in -> numpy arithmetic, torch in -> torch arithmetic, in the inputs' dtype.

Array = TypeVar("Array", Tensor, np.ndarray)


def points_to_box_frame(points: Array, boxes: Array, box_index: Array | None = None) -> Array:
    """Points into their boxes' frames, ``R(-heading) (p - centre)``.

    Args:
        points: (..., 3+C) LiDAR points (x, y, z used); a torch tensor or a numpy array.
        boxes: (..., 7) LiDAR boxes broadcasting against ``points``' leading dims
            (row-aligned, or e.g. (R, 1, 1, 1, 7) against (R, X, Y, Z, 3)); or, with
            ``box_index``, (M, 7) boxes of which point i takes ``boxes[box_index[i]]``.
        box_index: optional (P,) int64 box of each of the (P, 3+C) points (the trig is
            then evaluated once per box).

    Returns:
        (..., 3) box-frame coordinates ``(x', y', z')`` (x' along the heading), same
        library, dtype and device as the inputs. Unchecked: no validation, and
        differentiable (torch) in points and boxes.
    """
    c, s, cx, cy, cz = _box_params(boxes, box_index)
    dx, dy = points[..., 0] - cx, points[..., 1] - cy
    return _stack([dx * c + dy * s, dy * c - dx * s, points[..., 2] - cz])


def box_frame_to_points(local: Array, boxes: Array, box_index: Array | None = None) -> Array:
    """Inverse of :func:`points_to_box_frame`: box-frame points -> LiDAR, ``R(heading) p' + centre``.

    Args:
        local: (..., 3) box-frame coordinates; boxes, box_index: as in :func:`points_to_box_frame`.

    Returns:
        (..., 3) LiDAR points, same library, dtype and device as the inputs.
    """
    c, s, cx, cy, cz = _box_params(boxes, box_index)
    lx, ly = local[..., 0], local[..., 1]
    return _stack([lx * c - ly * s + cx, lx * s + ly * c + cy, local[..., 2] + cz])


def _box_params(boxes: Array, box_index: Array | None) -> tuple[Array, ...]:
    """``(cos heading, sin heading, x, y, z)`` of each box, gathered by ``box_index`` if given."""
    heading, x, y, z = boxes[..., 6], boxes[..., 0], boxes[..., 1], boxes[..., 2]
    if isinstance(boxes, np.ndarray):
        params = (np.cos(heading), np.sin(heading), x, y, z)
        return params if box_index is None else tuple(p[box_index] for p in params)
    params = (torch.cos(heading), torch.sin(heading), x, y, z)
    if box_index is None:
        return params
    return tuple(torch.stack(params).index_select(1, box_index))  # one gather of (5, M) -> (5, P)


def _stack(cols: list[Array]) -> Array:
    if isinstance(cols[0], np.ndarray):
        return np.stack(cols, axis=-1)
    return torch.stack(cols, dim=-1)


# --------------------------------------------------------------------------- corners

# Unit corner template (multiplied by (dx, dy, dz) / 2), OpenPCDet's order:
#
#        top (z+)            bottom (z-)         x+ forward (heading), y+ left
#     7 -------- 4        3 -------- 0
#     |          |  x+    |          |  x+      0,4 front-left    1,5 front-right
#     |          |  ^     |          |  ^       2,6 rear-right    3,7 rear-left
#     6 -------- 5        2 -------- 1
#
# i.e. corners 0-3 are the bottom face, 4-7 the top face, each clockwise seen
# from above starting at the front-left corner; corner k+4 is above corner k.
_CORNER_TEMPLATE = (
    (1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1),
    (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, 1),
)  # fmt: skip

# BEV corners in counter-clockwise order (seen from +z): front-right, front-left,
# rear-left, rear-right.
_BEV_CCW_TEMPLATE = ((1, -1), (1, 1), (-1, 1), (-1, -1))


def boxes_to_corners(boxes: Tensor) -> Tensor:
    """The 8 corners of each box, (N, 7) -> (N, 8, 3), LiDAR frame.

    Corner order (OpenPCDet's): 0-3 bottom face, 4-7 top face, each starting at
    the front-left corner (+dx/2, +dy/2 in the box frame) and going clockwise
    seen from above (front-left, front-right, rear-right, rear-left); corner
    ``k + 4`` is directly above corner ``k``.
    """
    check_boxes(boxes, "boxes_to_corners", "boxes")
    tmpl = torch.tensor(_CORNER_TEMPLATE, dtype=boxes.dtype, device=boxes.device) * 0.5  # (8, 3)
    local = boxes[:, None, 3:6] * tmpl[None]  # (N, 8, 3)
    return box_frame_to_points(local, boxes[:, None])  # (N, 8, 3)


def boxes_to_bev_corners(boxes: Tensor) -> Tensor:
    """The 4 bird's-eye-view corners, (N, 7) -> (N, 4, 2), counter-clockwise seen from +z.

    Order: front-right, front-left, rear-left, rear-right (box frame signs
    (+,-), (+,+), (-,+), (-,-) of (dx/2, dy/2)).
    """
    check_boxes(boxes, "boxes_to_bev_corners", "boxes")
    tmpl = torch.tensor(_BEV_CCW_TEMPLATE, dtype=boxes.dtype, device=boxes.device) * 0.5  # (4, 2)
    local = torch.nn.functional.pad(boxes[:, None, 3:5] * tmpl[None], (0, 1))  # (N, 4, 3), z' = 0
    return box_frame_to_points(local, boxes[:, None])[..., :2]  # (N, 4, 2)


# --------------------------------------------------------------------------- KITTI camera <-> LiDAR


def _calib_call(calib: Any, method: str, pts: Tensor, fn: str) -> Tensor:
    if not hasattr(calib, method):
        raise ValueError(f"{fn}: argument 'calib' must provide {method}(points), got {type(calib).__name__}")
    out = getattr(calib, method)(pts)
    out = torch.as_tensor(out).to(device=pts.device, dtype=pts.dtype)
    if out.shape != pts.shape:
        raise ValueError(f"{fn}: calib.{method} returned {_shape(out)} for input {_shape(pts)}")
    return out


def boxes_camera_to_lidar(boxes_cam: Tensor, calib: Any) -> Tensor:
    """KITTI camera boxes -> LiDAR boxes.

    Args:
        boxes_cam: (N, 7) ``x, y, z, l, h, w, rotation_y``; (x, y, z) is the
            bottom-face centre in the rectified camera frame (KITTI
            ``location``), (l, h, w) the KITTI dimensions reordered.
        calib: any object with ``rect_to_lidar(points (N,3) tensor) -> (N,3)``
            (``parta2.data.kitti.Calibration``).

    Returns:
        (N, 7) LiDAR boxes: centre ``rect_to_lidar(location) + (0, 0, h/2)``,
        ``(dx, dy, dz) = (l, w, h)``, ``heading = -(rotation_y + pi/2)`` wrapped
        into ``[-pi, pi)``.
    """
    fn = "boxes_camera_to_lidar"
    check_boxes(boxes_cam, fn, "boxes_cam")
    loc = _calib_call(calib, "rect_to_lidar", boxes_cam[:, 0:3].contiguous(), fn)
    l, h, w, ry = boxes_cam[:, 3], boxes_cam[:, 4], boxes_cam[:, 5], boxes_cam[:, 6]
    centre_z = loc[:, 2] + h / 2
    heading = limit_period(-(ry + math.pi / 2))
    return torch.stack([loc[:, 0], loc[:, 1], centre_z, l, w, h, heading], dim=1)


def boxes_lidar_to_camera(boxes: Tensor, calib: Any) -> Tensor:
    """LiDAR boxes -> KITTI camera boxes, the inverse of :func:`boxes_camera_to_lidar`.

    Args:
        boxes: (N, 7) LiDAR boxes.
        calib: any object with ``lidar_to_rect(points (N,3) tensor) -> (N,3)``.

    Returns:
        (N, 7) ``x, y, z, l, h, w, rotation_y`` with (x, y, z) the bottom-face
        centre in the rectified camera frame and ``rotation_y = -heading - pi/2``
        wrapped into ``[-pi, pi)`` (KITTI's range).
    """
    fn = "boxes_lidar_to_camera"
    check_boxes(boxes, fn, "boxes")
    bottom = boxes[:, 0:3].clone()
    bottom[:, 2] = bottom[:, 2] - boxes[:, 5] / 2
    loc = _calib_call(calib, "lidar_to_rect", bottom, fn)
    ry = limit_period(-boxes[:, 6] - math.pi / 2)
    return torch.stack([loc[:, 0], loc[:, 1], loc[:, 2], boxes[:, 3], boxes[:, 5], boxes[:, 4], ry], 1)


def enlarge_boxes(boxes: Tensor, extra: Tensor | float | tuple[float, float, float]) -> Tensor:
    """Grow each box by ``extra`` metres on its full size (``dx += e_x`` etc.), centre kept.

    Args:
        boxes: (N, 7).
        extra: scalar or (3,) added to (dx, dy, dz). ``0.2`` enlarges every side
            length by 0.2 m (0.1 m per face). Sizes are clamped at 0.

    Returns:
        (N, 7) new tensor.
    """
    check_boxes(boxes, "enlarge_boxes", "boxes")
    extra_t = torch.as_tensor(extra, dtype=boxes.dtype, device=boxes.device)
    if extra_t.dim() > 1 or (extra_t.dim() == 1 and extra_t.shape[0] != 3):
        raise ValueError(f"enlarge_boxes: argument 'extra' must be a scalar or (3,), got {_shape(extra_t)}")
    out = boxes.clone()
    out[:, 3:6] = (out[:, 3:6] + extra_t).clamp_min(0)
    return out
