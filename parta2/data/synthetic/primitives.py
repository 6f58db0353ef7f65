"""Geometric primitives of the simulated world and their ray intersections.

Every primitive is a solid placed in the LiDAR frame (x forward, y left, z up,
metres) by a centre ``c`` (3,) and a yaw about +z (CCW from +x, radians); its
shape is given in its *local* frame (the world rotated by ``-yaw`` about
``c``) by three half-extents ``half = (hx, hy, hz)``:

- ``BOX``: the box ``|x| <= hx, |y| <= hy, |z| <= hz``;
- ``CYL_Z``: a capped cylinder with axis local z (poles, trunks, legs):
  radius ``hx`` (``hy == hx``), half-height ``hz``;
- ``CYL_Y``: a capped cylinder with axis local y (wheels): radius ``hx``
  (``hz == hx``), half-width ``hy``;
- ``ELLIPSOID``: ``(x/hx)^2 + (y/hy)^2 + (z/hz)^2 <= 1`` (heads, crowns, bushes).

In every case ``half`` also bounds the primitive (its local axis-aligned
bounding box), which is what the angular footprint below uses.

All rays start at the sensor, the LiDAR origin, so a ray is its unit
direction ``d`` alone and a hit is the range ``t`` with the point ``t * d``.
The intersection routines work on *pairs*: K (ray, primitive) candidates given
as local-frame origins ``o`` (K,3) and directions ``d`` (K,3); they return the
entry range (K,) (``inf`` for a miss, or when the sensor is inside) and the
cosine of the incidence angle (K,) ``|n . d|`` for the intensity model.

Shapes: K pairs, P primitives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, CYL_Z, CYL_Y, ELLIPSOID = 0, 1, 2, 3
KIND_NAMES = {BOX: "box", CYL_Z: "cyl_z", CYL_Y: "cyl_y", ELLIPSOID: "ellipsoid"}


@dataclass
class PrimitiveSet:
    """P primitives as a structure of arrays (world / LiDAR frame).

    Fields: ``kind`` (P,) int8, ``center`` (P,3) float64, ``half`` (P,3)
    float64 local half-extents, ``yaw`` (P,) float64, ``reflectivity`` (P,)
    in [0,1], ``dropout`` (P,) extra probability of no return (glass),
    ``owner`` (P,) int64 index of the scene object the primitive belongs to.
    """

    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    reflectivity: np.ndarray
    dropout: np.ndarray
    owner: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def empty() -> PrimitiveSet:
        return PrimitiveSet(
            np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
            np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
        )

    @staticmethod
    def concatenate(sets: list[PrimitiveSet]) -> PrimitiveSet:
        if not sets:
            return PrimitiveSet.empty()
        return PrimitiveSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in _FIELDS))

    def select(self, index: np.ndarray) -> PrimitiveSet:
        return PrimitiveSet(*(getattr(self, f)[index] for f in _FIELDS))


_FIELDS = ("kind", "center", "half", "yaw", "reflectivity", "dropout", "owner")


def local_origin(center: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """The sensor origin in each primitive's local frame: ``R(-yaw) (0 - c)``, (P,3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = -center[:, 0], -center[:, 1]
    return np.stack([c * ox + s * oy, -s * ox + c * oy, -center[:, 2]], axis=1)


def angular_footprint(prims: PrimitiveSet) -> tuple[np.ndarray, ...]:
    """Conservative azimuth / elevation interval seen from the sensor, per primitive.

    Returns ``(az_lo, az_hi, el_lo, el_hi, d_min)`` (each (P,)): the azimuth
    interval [az_lo, az_hi] (radians, az_hi - az_lo <= 2 pi, az_lo may be
    below -pi) spanned by the four footprint corners of the bounding box, the
    elevation interval (radians) bounding it, and the smallest horizontal
    distance from the sensor's vertical axis to the footprint. A footprint
    that contains the sensor axis gets the full azimuth circle.
    """
    o = local_origin(prims.center, prims.yaw)
    hx, hy, hz = prims.half[:, 0], prims.half[:, 1], prims.half[:, 2]
    # Exact horizontal distances from the sensor axis to the footprint rectangle.
    d_min = np.hypot(np.maximum(np.abs(o[:, 0]) - hx, 0.0), np.maximum(np.abs(o[:, 1]) - hy, 0.0))
    d_max = np.hypot(np.abs(o[:, 0]) + hx, np.abs(o[:, 1]) + hy)
    # Azimuths of the footprint corners relative to the centre's azimuth.
    az_c = np.arctan2(prims.center[:, 1], prims.center[:, 0])
    cy, sy = np.cos(prims.yaw), np.sin(prims.yaw)
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sgn_y = np.array([1.0, -1.0, 1.0, -1.0])
    lx = hx[:, None] * sx[None]  # (P,4) local corner x
    ly = hy[:, None] * sgn_y[None]
    wx = prims.center[:, 0:1] + cy[:, None] * lx - sy[:, None] * ly
    wy = prims.center[:, 1:2] + sy[:, None] * lx + cy[:, None] * ly
    rel = np.arctan2(wy, wx) - az_c[:, None]
    rel = rel - 2.0 * np.pi * np.floor(rel / (2.0 * np.pi) + 0.5)  # wrap to [-pi, pi)
    az_lo = az_c + rel.min(axis=1)
    az_hi = az_c + rel.max(axis=1)
    inside = d_min <= 1e-9
    az_lo = np.where(inside, -np.pi, az_lo)
    az_hi = np.where(inside, np.pi, az_hi)
    z_lo = prims.center[:, 2] - hz
    z_hi = prims.center[:, 2] + hz
    near = np.maximum(d_min, 1e-6)
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, near, d_max))
    el_lo = np.arctan2(z_lo, np.where(z_lo > 0, d_max, near))
    return az_lo, az_hi, el_lo, el_hi, d_min


def intersect(kind: int, o: np.ndarray, d: np.ndarray, half: np.ndarray):
    """Entry range and incidence cosine of K rays with K primitives of one ``kind``.

    Args:
        o: (K,3) ray origins in the primitive's local frame.
        d: (K,3) unit ray directions in the local frame.
        half: (K,3) half-extents of the primitive of each pair.
    Returns:
        ``t`` (K,) entry range (``inf`` for no hit), ``cos`` (K,) ``|n . d|``.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == BOX:
            return _box(o, d, half)
        if kind == CYL_Z:
            return _cylinder(o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2],
                             half[:, 0], half[:, 2])
        if kind == CYL_Y:
            return _cylinder(o[:, 0], o[:, 2], o[:, 1], d[:, 0], d[:, 2], d[:, 1],
                             half[:, 0], half[:, 1])
        if kind == ELLIPSOID:
            return _ellipsoid(o, d, half)
    raise ValueError(f"unknown primitive kind {kind}")


def _box(o, d, half):
    """Slab test. The entry face is the axis whose near plane is crossed last."""
    inv = 1.0 / d
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tmin = np.minimum(t1, t2)  # (K,3)
    tmax = np.maximum(t1, t2)
    axis = np.argmax(tmin, axis=1)
    t_near = np.take_along_axis(tmin, axis[:, None], axis=1)[:, 0]
    t_far = tmax.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0.0)
    t = np.where(hit, t_near, np.inf)
    cos = np.abs(np.take_along_axis(d, axis[:, None], axis=1)[:, 0])
    return t, cos


def _cylinder(oa, ob, oc, da, db, dc, r, h):
    """Capped cylinder ``a^2 + b^2 <= r^2, |c| <= h`` (a, b radial, c axial)."""
    qa = da * da + db * db
    qb = oa * da + ob * db  # half of the linear coefficient
    qc = oa * oa + ob * ob - r * r
    disc = qb * qb - qa * qc
    t_side = (-qb - np.sqrt(disc)) / qa
    c_side = oc + t_side * dc
    side_ok = (disc >= 0.0) & (t_side > 0.0) & (np.abs(c_side) <= h) & (qc > 0.0)
    # The cap that faces the sensor (only if the sensor is outside the axial slab).
    cap = np.where(oc > 0.0, h, -h)
    t_cap = (cap - oc) / dc
    a_cap = oa + t_cap * da
    b_cap = ob + t_cap * db
    cap_ok = (np.abs(oc) > h) & (t_cap > 0.0) & (a_cap * a_cap + b_cap * b_cap <= r * r)
    t = np.where(side_ok, t_side, np.inf)
    t = np.where(cap_ok & (t_cap < t), t_cap, t)
    na = (oa + t_side * da) / r
    nb = (ob + t_side * db) / r
    cos = np.where(side_ok & ~(cap_ok & (t_cap < t_side)), np.abs(na * da + nb * db), np.abs(dc))
    return t, cos


def _ellipsoid(o, d, half):
    """Scale to the unit sphere; the ray parameter is unchanged by the scaling."""
    os_ = o / half
    ds = d / half
    qa = (ds * ds).sum(axis=1)
    qb = (os_ * ds).sum(axis=1)
    qc = (os_ * os_).sum(axis=1) - 1.0
    disc = qb * qb - qa * qc
    t = (-qb - np.sqrt(disc)) / qa
    hit = (disc >= 0.0) & (t > 0.0) & (qc > 0.0)
    t = np.where(hit, t, np.inf)
    n = (o + t[:, None] * d) / (half * half)  # gradient of the implicit function
    n_norm = np.linalg.norm(n, axis=1)
    cos = np.abs((n * d).sum(axis=1)) / np.where(n_norm > 0, n_norm, 1.0)
    return t, cos
