"""A scene: ground, and objects placed on it without collisions.

Frames: the LiDAR frame (x forward, y left, z up, sensor at the origin).
An object is a ``Template`` (see ``objects``) put down at ground position
(x, y) with a heading (yaw about +z, CCW from +x, radians); its label box in
the project's box convention (DESIGN §2: geometric centre, dx along the
heading, dy, dz, heading) is ``SceneObject.box``.

Placement is rejection sampling in bird's-eye view: a new object's footprint
(its box, grown by a clearance) must not intersect any placed footprint whose
height interval overlaps its own (so a pedestrian may walk under a tree's
crown but not through its trunk). Tests build scenes by hand with
``Scene.add``; ``layout.random_scene`` builds the street scenes of the
dataset with the same calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ground import GroundModel
from .objects import Template
from .primitives import PrimitiveSet


@dataclass(eq=False)
class SceneObject:
    """A placed object: its name (class or clutter type), template, label box (7,)
    in the LiDAR frame, whether it is a target class (gets a label), and
    ``origin`` (3,) the ground point its template frame sits on."""

    name: str
    template: Template
    box: np.ndarray
    target: bool
    origin: np.ndarray


def rotated_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV overlap of one rectangle ``a`` (5,) [x, y, dx, dy, heading] against
    M rectangles ``b`` (M,5) by the separating-axis test; returns (M,) bool."""
    if b.shape[0] == 0:
        return np.zeros(0, bool)
    ca, sa = np.cos(a[4]), np.sin(a[4])
    cb, sb = np.cos(b[:, 4]), np.sin(b[:, 4])
    t = b[:, :2] - a[:2]  # (M,2)
    axes_a = np.array([[ca, sa], [-sa, ca]])  # (2,2)
    axes_b = np.stack([np.stack([cb, sb], 1), np.stack([-sb, cb], 1)], 1)  # (M,2,2)
    ha = a[2:4] / 2
    hb = b[:, 2:4] / 2
    sep = np.zeros(b.shape[0], bool)
    for k in range(2):  # the axes of a
        ax = axes_a[k]
        ra = ha[k]
        rb = hb[:, 0] * np.abs(axes_b[:, 0] @ ax) + hb[:, 1] * np.abs(axes_b[:, 1] @ ax)
        sep |= np.abs(t @ ax) > ra + rb
    for k in range(2):  # the axes of b
        ax = axes_b[:, k]  # (M,2)
        ra = ha[0] * np.abs(ax @ axes_a[0]) + ha[1] * np.abs(ax @ axes_a[1])
        sep |= np.abs((t * ax).sum(1)) > ra + hb[:, k]
    return ~sep


class Scene:
    """Ground plus placed objects. ``add`` places one; ``primitives`` compiles the world."""

    def __init__(self, ground: GroundModel | None = None):
        self.ground = ground if ground is not None else GroundModel()
        self.objects: list[SceneObject] = []
        self._foot = np.zeros((0, 5))  # [x, y, dx, dy, heading] incl. clearance
        self._zr = np.zeros((0, 2))  # [z_lo, z_hi]

    def reserve(self, x: float, y: float, dx: float, dy: float, heading: float = 0.0,
                z_range: tuple[float, float] = (-1e9, 1e9)) -> None:
        """Block a footprint for later placements (e.g. the ego vehicle)."""
        self._foot = np.vstack([self._foot, [x, y, dx, dy, heading]])
        self._zr = np.vstack([self._zr, list(z_range)])

    def collides(self, foot: np.ndarray, z_range) -> bool:
        """Whether footprint ``foot`` (5,) with height interval ``z_range`` hits a placed one."""
        over = rotated_overlap(foot, self._foot)
        if not over.any():
            return False
        zr = self._zr[over]
        return bool(((zr[:, 0] < z_range[1]) & (zr[:, 1] > z_range[0])).any())

    def add(self, template: Template, x: float, y: float, heading: float, z: float | None = None,
            clearance: float = 0.0, check: bool = True) -> SceneObject | None:
        """Place ``template`` with its origin at ground point (x, y) (``z``: the ground
        height there unless given). Returns the object, or None if it would collide
        (see ``Template.footprints``; each footprint grown by ``clearance`` per side)."""
        if z is None:
            z = float(self.ground.height(x, y))
        c, s = np.cos(heading), np.sin(heading)
        bc = template.box_center
        size = template.box_size
        box = np.array([x + c * bc[0] - s * bc[1], y + s * bc[0] + c * bc[1], z + bc[2],
                        size[0], size[1], size[2], heading])
        rects, zr = template.footprints()
        feet = np.stack([x + c * rects[:, 0] - s * rects[:, 1],
                         y + s * rects[:, 0] + c * rects[:, 1],
                         rects[:, 2] + 2 * clearance, rects[:, 3] + 2 * clearance,
                         np.full(len(rects), heading)], 1)
        zr = zr + z
        if check and any(self.collides(f, r) for f, r in zip(feet, zr)):
            return None
        self._foot = np.vstack([self._foot, feet])
        self._zr = np.vstack([self._zr, zr])
        obj = SceneObject(template.name, template, box, template.target, np.array([x, y, z]))
        self.objects.append(obj)
        return obj

    def primitives(self) -> PrimitiveSet:
        """All primitives in the LiDAR frame; ``owner`` indexes ``self.objects``."""
        sets = []
        for i, obj in enumerate(self.objects):
            t = obj.template
            h = obj.box[6]
            c, s = np.cos(h), np.sin(h)
            lc = t.center
            center = np.stack([c * lc[:, 0] - s * lc[:, 1], s * lc[:, 0] + c * lc[:, 1], lc[:, 2]],
                              1) + obj.origin
            k = len(t.kind)
            sets.append(PrimitiveSet(t.kind, center, t.half, np.full(k, h), t.reflectivity,
                                     t.dropout, np.full(k, i, np.int64)))
        return PrimitiveSet.concatenate(sets)

    def target_indices(self) -> np.ndarray:
        return np.array([i for i, o in enumerate(self.objects) if o.target], np.int64)
