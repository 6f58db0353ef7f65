"""Anchor generation for Part-A²-anchor (paper §3.1.3; DESIGN.md §4).

Each BEV cell of the stride-8 map carries, for every class, one anchor per
rotation (0 and 90°) of that class's size, standing on ``bottom_z``. Cell
centres are used (the paper's "each pixel on the bird-view feature map has one
anchor"; OpenPCDet's ``align_center: True``): the anchor of cell (i, j) sits at
``x0 + (j + 0.5) * (x1 - x0) / W8``, ``y0 + (i + 0.5) * (y1 - y0) / H8``. OpenPCDet's
PartA2.yaml sets ``align_center: False`` instead (``anchor_head.align_center``), which spreads the W8 anchors of a row
from ``x0`` to ``x1`` inclusive (stride ``(x1 - x0) / (W8 - 1)``): the grid stretched by
half a cell outwards at both edges, exact only in the middle (docs/decisions.md).

Layout, shared with the head's outputs: anchors are flattened in the order
``(y, x, a)`` with ``a`` running over (class, rotation), class-major:
``N = H8 * W8 * A``, ``A = sum over classes of len(rotations)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from parta2.model.config import AnchorClassConfig

__all__ = ["AnchorSet", "generate_anchors", "AnchorCache"]


@dataclass
class AnchorSet:
    """Anchors of one feature map (the same for every frame of a batch).

    Attributes:
        boxes: (N, 7) LiDAR boxes, flattened ``(y, x, a)``.
        labels: (N,) int64 class label 1..K of each anchor.
        feature_shape: (H8, W8).
        num_per_location: A.
    """

    boxes: Tensor
    labels: Tensor
    feature_shape: tuple[int, int]
    num_per_location: int

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def _centres(lo: float, hi: float, n: int, align_center: bool, device, dtype) -> Tensor:
    """(n,) anchor centres along one axis (edge to edge: in float64, rounded once, as
    OpenPCDet's ``torch.arange`` with a float step)."""
    if align_center:
        return lo + (torch.arange(n, device=device, dtype=dtype) + 0.5) * ((hi - lo) / n)
    i = torch.arange(n, device=device, dtype=torch.float64)
    return (lo + i * ((hi - lo) / max(n - 1, 1))).to(dtype)


def generate_anchors(feature_shape: tuple[int, int],
                     point_cloud_range: tuple[float, float, float, float, float, float],
                     classes: list[AnchorClassConfig], device=None,
                     dtype: torch.dtype = torch.float32, align_center: bool = True) -> AnchorSet:
    """Anchors of a (H8, W8) BEV map covering ``point_cloud_range``; class k = classes[k-1].

    ``align_center=False``: OpenPCDet's edge-to-edge spread (module docstring).
    """
    h, w = (int(s) for s in feature_shape)
    x0, y0, _, x1, y1, _ = (float(v) for v in point_cloud_range)
    xs = _centres(x0, x1, w, align_center, device, dtype)
    ys = _centres(y0, y1, h, align_center, device, dtype)
    protos, labels = [], []
    for k, c in enumerate(classes, start=1):
        l, wd, ht = c.size
        for rot in c.rotations:
            protos.append([0.0, 0.0, c.bottom_z + ht / 2.0, l, wd, ht, rot])
            labels.append(k)
    proto = torch.tensor(protos, device=device, dtype=dtype)  # (A, 7)
    a = proto.shape[0]
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (H8, W8)
    boxes = proto.expand(h, w, a, 7).clone()  # (H8, W8, A, 7)
    boxes[..., 0] = grid_x[:, :, None]
    boxes[..., 1] = grid_y[:, :, None]
    lab = torch.tensor(labels, device=device, dtype=torch.int64).expand(h, w, a)
    return AnchorSet(boxes=boxes.reshape(-1, 7), labels=lab.reshape(-1), feature_shape=(h, w),
                     num_per_location=a)


class AnchorCache:
    """Generates anchors once per (feature shape, range, device, dtype)."""

    def __init__(self, classes: list[AnchorClassConfig], align_center: bool = True):
        self.classes = list(classes)
        self.align_center = bool(align_center)
        self._cache: dict[tuple, AnchorSet] = {}

    @property
    def num_per_location(self) -> int:
        return sum(len(c.rotations) for c in self.classes)

    def __call__(self, feature_shape: tuple[int, int], point_cloud_range, device,
                 dtype: torch.dtype = torch.float32) -> AnchorSet:
        key = (tuple(int(s) for s in feature_shape), tuple(float(v) for v in point_cloud_range),
               str(device), dtype)
        if key not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[key] = generate_anchors(feature_shape, point_cloud_range, self.classes,
                                                device, dtype, self.align_center)
        return self._cache[key]
