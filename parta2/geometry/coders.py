"""Box coders: residual (anchors), bin-based (anchor-free), part-location targets.

Paper equations by LaTeX label: the residuals eqn:reg_targets, the bins eqn:bin-based and
ort_loss.

Boxes follow DESIGN.md §2: (..., 7) ``x, y, z, dx, dy, dz, heading``, centre
in metres, heading CCW from +x in radians.

Shape shorthand: N anchors / points (any leading dims ``...`` where stated),
Bx = 2 S / delta centre bins per axis, Bh heading bins.

- :class:`ResidualCoder` (Part-A2-anchor): ``encode(boxes, anchors)`` gives
  ``(dx/d, dy/d, dz/h_a, log(l/l_a), log(w/w_a), log(h/h_a), theta - theta_a)``
  with ``d = sqrt(l_a^2 + w_a^2)``; the angle residual stays raw so that
  :func:`add_sin_difference` can turn it into ``sin(theta_pred - theta_gt)`` in
  the loss, and :func:`direction_targets` gives the direction-classifier bins
  that :meth:`ResidualCoder.decode` uses to resolve the pi ambiguity
  (OpenPCDet's ``dir_offset`` / ``dir_limit_offset`` scheme).
- :class:`BinCoder` (Part-A2-free): x, y of the centre as bin + residual in a
  search range S around the point, heading as 12 bins over 2 pi + residual,
  z and log sizes as residuals (w.r.t. the point's z and the class mean size).
- :class:`PointResidualCoder` (OpenPCDet's Part-A2-free): one box per point as 8
  residuals ``((x - x_p)/d, (y - y_p)/d, (z - z_p)/h_m, log(l/l_m), log(w/w_m),
  log(h/h_m), cos(theta), sin(theta))`` w.r.t. the point and its class mean size
  ``(l_m, w_m, h_m)``, ``d = sqrt(l_m^2 + w_m^2)``.
- :func:`part_location_targets`: intra-object part locations in [0, 1]^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from parta2.capture import capturing
from parta2.geometry.boxes import check_points, limit_period, points_to_box_frame

__all__ = [
    "ResidualCoder",
    "add_sin_difference",
    "direction_targets",
    "BinCoder",
    "BinTargets",
    "PointResidualCoder",
    "BinPredictions",
    "take_bin",
    "part_location_targets",
    "DIR_OFFSET",
    "DIR_LIMIT_OFFSET",
]

# OpenPCDet's direction classifier defaults (DIR_OFFSET 0.78539, DIR_LIMIT_OFFSET 0.0).
DIR_OFFSET = math.pi / 4
DIR_LIMIT_OFFSET = 0.0
# Sizes are clamped to this (metres) before taking logs, so a degenerate box
# never produces -inf targets.
_MIN_SIZE = 1e-5


def _check_last7(t: Tensor, fn: str, name: str, finite: bool = True) -> None:
    if not isinstance(t, Tensor) or t.dim() < 1 or t.shape[-1] != 7:
        got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"{fn}: argument '{name}' must be (...,7), got {got}")
    if not t.is_floating_point():
        raise ValueError(f"{fn}: argument '{name}' must be a floating tensor, got {t.dtype}")
    if finite and not capturing() and t.numel() and not bool(
            torch.isfinite(t).all()):
        raise ValueError(f"{fn}: argument '{name}' contains non-finite values (nan/inf)")


# --------------------------------------------------------------------------- residual coder


class ResidualCoder:
    """Anchor residual coder of the paper's eq. eqn:reg_targets (SECOND / OpenPCDet ``ResidualCoder``).

    Works on any leading shape ``(..., 7)``; ``boxes`` and ``anchors`` broadcast.
    """

    code_size = 7

    def encode(self, boxes: Tensor, anchors: Tensor) -> Tensor:
        """GT boxes (..., 7) relative to anchors (..., 7) -> deltas (..., 7).

        ``(x_g - x_a)/d, (y_g - y_a)/d, (z_g - z_a)/dz_a, log(dx_g/dx_a),
        log(dy_g/dy_a), log(dz_g/dz_a), heading_g - heading_a`` with
        ``d = sqrt(dx_a^2 + dy_a^2)``; the angle residual is raw (not wrapped).
        """
        fn = "ResidualCoder.encode"
        _check_last7(boxes, fn, "boxes")
        _check_last7(anchors, fn, "anchors")
        ga = anchors[..., 3:6].clamp_min(_MIN_SIZE)
        gb = boxes[..., 3:6].clamp_min(_MIN_SIZE)
        diag = torch.sqrt(ga[..., 0] ** 2 + ga[..., 1] ** 2)
        xt = (boxes[..., 0] - anchors[..., 0]) / diag
        yt = (boxes[..., 1] - anchors[..., 1]) / diag
        zt = (boxes[..., 2] - anchors[..., 2]) / ga[..., 2]
        st = torch.log(gb / ga)  # (..., 3)
        rt = boxes[..., 6] - anchors[..., 6]
        return torch.cat([torch.stack([xt, yt, zt], -1), st, rt[..., None]], dim=-1)

    def decode(
        self,
        deltas: Tensor,
        anchors: Tensor,
        dir_labels: Tensor | None = None,
        dir_offset: float = DIR_OFFSET,
        dir_limit_offset: float = DIR_LIMIT_OFFSET,
        num_dir_bins: int = 2,
    ) -> Tensor:
        """Deltas (..., 7) on anchors (..., 7) -> boxes (..., 7), inverse of :meth:`encode`.

        With ``dir_labels`` (...,) int (the argmax of the direction classifier),
        the heading is folded into the direction bin, as OpenPCDet::

            period = 2 pi / num_dir_bins
            r = limit_period(heading - dir_offset, dir_limit_offset, period)
            heading = r + dir_offset + period * dir_labels

        which recovers the GT heading (mod 2 pi) for the bins of
        :func:`direction_targets` with the same ``dir_offset`` and
        ``dir_limit_offset = 0``. Non-finite deltas pass through (no check).
        """
        fn = "ResidualCoder.decode"
        _check_last7(deltas, fn, "deltas", finite=False)
        _check_last7(anchors, fn, "anchors")
        ga = anchors[..., 3:6].clamp_min(_MIN_SIZE)
        diag = torch.sqrt(ga[..., 0] ** 2 + ga[..., 1] ** 2)
        x = deltas[..., 0] * diag + anchors[..., 0]
        y = deltas[..., 1] * diag + anchors[..., 1]
        z = deltas[..., 2] * ga[..., 2] + anchors[..., 2]
        sizes = torch.exp(deltas[..., 3:6]) * ga
        heading = deltas[..., 6] + anchors[..., 6]
        if dir_labels is not None:
            period = 2 * math.pi / num_dir_bins
            r = limit_period(heading - dir_offset, dir_limit_offset, period)
            heading = r + dir_offset + period * dir_labels.to(heading.dtype)
        return torch.cat([torch.stack([x, y, z], -1), sizes, heading[..., None]], dim=-1)


def add_sin_difference(a: Tensor, b: Tensor, dim: int = 6) -> tuple[Tensor, Tensor]:
    """Replace the angle channel so that ``a' - b' = sin(a - b)`` (SECOND's sin-difference).

    Args:
        a, b: (..., C) predictions and targets (C > dim), e.g. residual deltas.
        dim: the angle channel.

    Returns:
        ``(a', b')`` copies with ``a'[..., dim] = sin(a) cos(b)`` and
        ``b'[..., dim] = cos(a) sin(b)``; feed them to smooth-L1.
    """
    if a.shape[-1] <= dim or b.shape[-1] <= dim:
        raise ValueError(f"add_sin_difference: arguments need > {dim} channels, got {tuple(a.shape)}, {tuple(b.shape)}")
    sa = torch.sin(a[..., dim : dim + 1]) * torch.cos(b[..., dim : dim + 1])
    sb = torch.cos(a[..., dim : dim + 1]) * torch.sin(b[..., dim : dim + 1])
    a2 = torch.cat([a[..., :dim], sa, a[..., dim + 1 :]], dim=-1)
    b2 = torch.cat([b[..., :dim], sb, b[..., dim + 1 :]], dim=-1)
    return a2, b2


def direction_targets(
    gt_heading: Tensor,
    anchor_heading: Tensor | None = None,
    offset: float = DIR_OFFSET,
    num_bins: int = 2,
) -> Tensor:
    """Direction-classifier targets (...,) int64 in ``[0, num_bins)``.

    ``floor(limit_period(gt_heading - offset, 0, 2 pi) / (2 pi / num_bins))``:
    the bin of the *absolute* GT heading (OpenPCDet's ``get_direction_target``
    with ``dir_limit_offset = 0``). With the default offset pi/4 and 2 bins,
    bin 1 is heading in ``[-3 pi/4, pi/4)`` (mod 2 pi) and bin 0 the rest.

    Args:
        gt_heading: (...,) absolute GT headings (radians), e.g. the GT box's
            heading, or ``deltas[..., 6] + anchors[..., 6]``.
        anchor_heading: (...,) optional; accepted for symmetry with the
            encoder and only shape-checked — the bins do not depend on it
            (the anchors' 0 / 90 deg headings are resolved by the residual).
        offset: ``dir_offset`` (must match :meth:`ResidualCoder.decode`).
        num_bins: number of direction bins.
    """
    if anchor_heading is not None and anchor_heading.shape != gt_heading.shape:
        raise ValueError(
            f"direction_targets: argument 'anchor_heading' must match gt_heading {tuple(gt_heading.shape)}, "
            f"got {tuple(anchor_heading.shape)}"
        )
    period = 2 * math.pi / num_bins
    rot = limit_period(gt_heading - offset, 0.0, 2 * math.pi)
    return torch.floor(rot / period).long().clamp(0, num_bins - 1)


# --------------------------------------------------------------------------- bin coder


@dataclass
class BinTargets:
    """Bin-coder regression targets for N foreground points (paper eqs. eqn:bin-based, ort_loss).

    Attributes:
        bin_x, bin_y: (N,) int64 centre bins in ``[0, Bx)``.
        res_x, res_y: (N,) centre residual inside the bin, in bin units, ``[-0.5, 0.5)``.
        bin_heading: (N,) int64 heading bins in ``[0, Bh)``.
        res_heading: (N,) heading residual in half-bin units, ``[-1, 1)``.
        res_z: (N,) ``z_centre - z_point`` in metres.
        res_size: (N, 3) ``log((dx, dy, dz) / mean_size)``.
        in_range: (N,) bool, False where the centre is outside the search range
            (its bins / residuals are clamped to the range border).
    """

    bin_x: Tensor
    res_x: Tensor
    bin_y: Tensor
    res_y: Tensor
    bin_heading: Tensor
    res_heading: Tensor
    res_z: Tensor
    res_size: Tensor
    in_range: Tensor


@dataclass
class BinPredictions:
    """A point head's raw bin-coder outputs, split from its (N, C) tensor by :meth:`BinCoder.split`.

    Attributes:
        x_logits, y_logits: (N, Bx) centre bin logits.
        x_res, y_res: (N, Bx) per-bin centre residuals (bin units).
        heading_logits: (N, Bh) heading bin logits.
        heading_res: (N, Bh) per-bin heading residuals (half-bin units).
        z_res: (N,) z residual (metres). size_res: (N, 3) log-size residuals.
    """

    x_logits: Tensor
    y_logits: Tensor
    x_res: Tensor
    y_res: Tensor
    heading_logits: Tensor
    heading_res: Tensor
    z_res: Tensor
    size_res: Tensor


def take_bin(values: Tensor, bins: Tensor) -> Tensor:
    """Per-row pick: ``values[i, bins[i]]``; (N, B) x (N,) int -> (N,). (Residual of the GT bin.)"""
    return values.gather(1, bins.long()[:, None])[:, 0]


class BinCoder:
    """Bin-based point -> box coder of Part-A2-free (paper eqs. eqn:bin-based, ort_loss; PointRCNN's scheme).

    Args:
        search_range: S, metres; centre offsets in ``[-S, S)`` per axis are binned.
        bin_size: delta, metres (``2 S / delta`` bins per axis).
        num_heading_bins: bins over 2 pi.

    Channel layout of a prediction tensor (N, C), ``C = 4 Bx + 2 Bh + 4``:
    ``[x_logits Bx | y_logits Bx | x_res Bx | y_res Bx | heading_logits Bh |
    heading_res Bh | z_res 1 | size_res 3]``.
    """

    def __init__(self, search_range: float = 3.0, bin_size: float = 0.5, num_heading_bins: int = 12):
        num = 2 * search_range / bin_size
        if search_range <= 0 or bin_size <= 0 or abs(num - round(num)) > 1e-6 or num_heading_bins < 1:
            raise ValueError(
                "BinCoder: 2 * search_range / bin_size must be a positive integer and num_heading_bins >= 1, "
                f"got search_range={search_range}, bin_size={bin_size}, num_heading_bins={num_heading_bins}"
            )
        self.search_range = float(search_range)
        self.bin_size = float(bin_size)
        self.num_bins = int(round(num))
        self.num_heading_bins = int(num_heading_bins)
        self.heading_bin_size = 2 * math.pi / num_heading_bins

    @property
    def num_channels(self) -> int:
        """C, the width of a prediction tensor."""
        return 4 * self.num_bins + 2 * self.num_heading_bins + 4

    def encode(self, points: Tensor, gt_boxes: Tensor, mean_sizes: Tensor) -> BinTargets:
        """Targets of each point for its GT box.

        Args:
            points: (N, 3+C) foreground points, LiDAR frame.
            gt_boxes: (N, 7) the GT box of each point.
            mean_sizes: (N, 3) the class mean (dx, dy, dz) of each point's box.
        """
        fn = "BinCoder.encode"
        check_points(points, fn, "points")
        _check_rows(gt_boxes, points.shape[0], 7, fn, "gt_boxes")
        _check_rows(mean_sizes, points.shape[0], 3, fn, "mean_sizes")
        S, d, nb = self.search_range, self.bin_size, self.num_bins
        shift = gt_boxes[:, 0:2] - points[:, 0:2] + S  # (N, 2) in [0, 2S) when in range
        in_range = ((shift >= 0) & (shift < 2 * S)).all(dim=1)
        shift = shift.clamp(0, 2 * S - 1e-4 * d)
        bins = torch.floor(shift / d).long().clamp(0, nb - 1)
        res = (shift - (bins.to(shift.dtype) * d + d / 2)) / d
        w = self.heading_bin_size
        rot = limit_period(gt_boxes[:, 6] + w / 2, 0.0, 2 * math.pi)  # ((theta + w/2) mod 2pi)
        hbin = torch.floor(rot / w).long().clamp(0, self.num_heading_bins - 1)
        hres = (rot - (hbin.to(rot.dtype) * w + w / 2)) * (2 / w)
        size = gt_boxes[:, 3:6].clamp_min(_MIN_SIZE) / mean_sizes.clamp_min(_MIN_SIZE)
        return BinTargets(
            bin_x=bins[:, 0], res_x=res[:, 0], bin_y=bins[:, 1], res_y=res[:, 1],
            bin_heading=hbin, res_heading=hres, res_z=gt_boxes[:, 2] - points[:, 2],
            res_size=torch.log(size), in_range=in_range,
        )  # fmt: skip

    def split(self, preds: Tensor) -> BinPredictions:
        """Split a (N, C) prediction tensor into its named parts (views)."""
        if not isinstance(preds, Tensor) or preds.dim() != 2 or preds.shape[1] != self.num_channels:
            got = tuple(preds.shape) if isinstance(preds, Tensor) else type(preds).__name__
            raise ValueError(f"BinCoder.split: argument 'preds' must be (N,{self.num_channels}), got {got}")
        nb, nh = self.num_bins, self.num_heading_bins
        parts = torch.split(preds, [nb, nb, nb, nb, nh, nh, 1, 3], dim=1)
        return BinPredictions(*parts[:6], z_res=parts[6][:, 0], size_res=parts[7])

    def targets_to_predictions(self, targets: BinTargets, logit: float = 10.0) -> Tensor:
        """A (N, C) prediction tensor that decodes to the targets' boxes (tests, debugging)."""
        n = targets.bin_x.shape[0]
        dtype = targets.res_x.dtype
        nb, nh = self.num_bins, self.num_heading_bins
        out = torch.zeros(n, self.num_channels, dtype=dtype, device=targets.res_x.device)
        rows = torch.arange(n, device=out.device)
        out[rows, targets.bin_x] = logit
        out[rows, nb + targets.bin_y] = logit
        out[rows, 2 * nb + targets.bin_x] = targets.res_x
        out[rows, 3 * nb + targets.bin_y] = targets.res_y
        out[rows, 4 * nb + targets.bin_heading] = logit
        out[rows, 4 * nb + nh + targets.bin_heading] = targets.res_heading
        out[:, 4 * nb + 2 * nh] = targets.res_z
        out[:, 4 * nb + 2 * nh + 1 :] = targets.res_size
        return out

    def decode(self, points: Tensor, preds: Tensor | BinPredictions, mean_sizes: Tensor) -> Tensor:
        """Boxes (N, 7) from each point's predictions: argmax bins + their residuals.

        Args:
            points: (N, 3+C) the points that predicted.
            preds: (N, C) raw head output (layout in the class docstring) or
                its :class:`BinPredictions`.
            mean_sizes: (N, 3) class mean (dx, dy, dz) of each point's predicted class.

        Returns:
            (N, 7) boxes, heading wrapped into ``[-pi, pi)``.
        """
        fn = "BinCoder.decode"
        check_points(points, fn, "points")
        p = preds if isinstance(preds, BinPredictions) else self.split(preds)
        n = points.shape[0]
        _check_rows(p.x_logits, n, self.num_bins, fn, "preds")
        _check_rows(mean_sizes, n, 3, fn, "mean_sizes")
        S, d, w = self.search_range, self.bin_size, self.heading_bin_size
        bx, by = p.x_logits.argmax(dim=1), p.y_logits.argmax(dim=1)
        x = points[:, 0] - S + (bx.to(points.dtype) + 0.5 + take_bin(p.x_res, bx)) * d
        y = points[:, 1] - S + (by.to(points.dtype) + 0.5 + take_bin(p.y_res, by)) * d
        bh = p.heading_logits.argmax(dim=1)
        heading = limit_period(bh.to(points.dtype) * w + take_bin(p.heading_res, bh) * (w / 2))
        z = points[:, 2] + p.z_res
        sizes = mean_sizes * torch.exp(p.size_res)
        return torch.cat([torch.stack([x, y, z], 1), sizes, heading[:, None]], dim=1)


class PointResidualCoder:
    """Per-point residual box coder (module docstring; OpenPCDet ``PointResidualCoder`` with
    ``use_mean_size``). ``points`` (N, 3) LiDAR xyz, ``mean_sizes`` (N, 3) the class mean
    (dx, dy, dz) of each row, codes (N, 8)."""

    num_channels = 8

    def encode(self, boxes: Tensor, points: Tensor, mean_sizes: Tensor) -> Tensor:
        """GT boxes (N, 7) of the points (N, 3) -> codes (N, 8)."""
        sizes = boxes[:, 3:6].clamp_min(_MIN_SIZE)
        diag = torch.sqrt(mean_sizes[:, 0] ** 2 + mean_sizes[:, 1] ** 2)
        xy = (boxes[:, :2] - points[:, :2]) / diag[:, None]
        z = (boxes[:, 2:3] - points[:, 2:3]) / mean_sizes[:, 2:3]
        heading = boxes[:, 6:7]
        return torch.cat([xy, z, torch.log(sizes / mean_sizes), torch.cos(heading),
                          torch.sin(heading)], dim=1)

    def decode(self, codes: Tensor, points: Tensor, mean_sizes: Tensor) -> Tensor:
        """Codes (N, 8) -> boxes (N, 7), heading ``atan2(sin, cos)`` in [-pi, pi]."""
        _check_rows(codes, points.shape[0], self.num_channels, "PointResidualCoder.decode", "codes")
        diag = torch.sqrt(mean_sizes[:, 0] ** 2 + mean_sizes[:, 1] ** 2)
        xy = codes[:, :2] * diag[:, None] + points[:, :2]
        z = codes[:, 2:3] * mean_sizes[:, 2:3] + points[:, 2:3]
        sizes = torch.exp(codes[:, 3:6]) * mean_sizes
        heading = torch.atan2(codes[:, 7:8], codes[:, 6:7])
        return torch.cat([xy, z, sizes, heading], dim=1)


def _check_rows(t: Tensor, n: int, cols: int, fn: str, name: str) -> None:
    if not isinstance(t, Tensor) or t.shape != (n, cols):
        got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"{fn}: argument '{name}' must be ({n},{cols}), got {got}")
    if not t.is_floating_point():
        raise ValueError(f"{fn}: argument '{name}' must be a floating tensor, got {t.dtype}")


# --------------------------------------------------------------------------- part locations


PART_FRAMES = ("box", "axis")


def axis_flipped(headings: Tensor) -> Tensor:
    """Bool mask (same shape): the headings outside ``[-pi/2, pi/2)``, i.e. those whose box
    frame the ``"axis"`` part frame turns by pi (:func:`part_location_targets`)."""
    return torch.remainder(headings + math.pi / 2, 2 * math.pi) >= math.pi


def part_location_targets(points: Tensor, boxes: Tensor, clamp: bool = False,
                          frame: str = "box") -> Tensor:
    """Intra-object part location of each point in its box (DESIGN.md §2), (N, 3).

    ``R(-heading) (p - centre) / (dx, dy, dz) + 0.5``: (0.5, 0.5, 0.5) is the box
    centre, (1, ·, ·) the front face (+dx/2 along the heading), (·, 1, ·) the
    left face, (·, ·, 1) the top.

    ``frame="axis"`` takes the heading modulo pi, folded into ``[-pi/2, pi/2)``: the same
    cuboid, so x and y no longer tell front from back -- (1, ·, ·) is then the end whose
    outward axis points to LiDAR +x (of the two ends, the one with cos > 0; at exactly
    +-pi/2 the end towards -y). Computed as the ``"box"`` values with x and y turned to
    ``1 -`` them where :func:`axis_flipped` marks the box, so the fold is the one stage II
    applies (``parta2.model.roi_head.pool_rois``) to the last rounding step. The frame has a
    seam: a car whose heading crosses +-pi/2 by a hair swaps its x and y ends.

    Args:
        points: (N, 3+C) points, LiDAR frame.
        boxes: (N, 7) the box of each point (row-aligned).
        clamp: clamp into [0, 1] (points on a face within tolerance, or
            outside the box, otherwise give values slightly outside).
        frame: ``"box"`` (the paper) or ``"axis"``.
    """
    fn = "part_location_targets"
    check_points(points, fn, "points")
    _check_rows(boxes, points.shape[0], 7, fn, "boxes")
    if frame not in PART_FRAMES:
        raise ValueError(f"{fn}: frame must be one of {PART_FRAMES}, got {frame!r}")
    local = points_to_box_frame(points, boxes)  # (N, 3)
    out = local / boxes[:, 3:6].clamp_min(_MIN_SIZE) + 0.5
    if frame == "axis":
        flip = axis_flipped(boxes[:, 6:7])  # (N, 1)
        out = torch.cat([torch.where(flip, 1.0 - out[:, :2], out[:, :2]), out[:, 2:]], dim=1)
    return out.clamp(0, 1) if clamp else out
