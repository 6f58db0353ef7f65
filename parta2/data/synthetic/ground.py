"""The ground of the simulated world: a gently sloped, rough surface with kerbs.

LiDAR frame (x forward, y left, z up, metres, sensor at the origin). The
ground is the plane ``z = z0 + sx * x + sy * y`` (``z0`` about -1.73 m: the
HDL-64E of KITTI sits 1.73 m above the road), raised by the kerb height on
sidewalks, plus a small roughness ``r(x, y)`` (a sum of a few sinusoids, a
few centimetres). Roads are described in the *road frame* ``(u, v)``: u the
arc length along the main road's reference line, v the signed distance to its
left. The reference line passes through the origin at yaw ``road_yaw`` (from
the LiDAR x axis) and bends with constant curvature ``road_curv`` (1/m,
positive: the road turns left; 0: straight), so the road's direction at u is
``road_yaw + road_curv * u`` (``road_heading``). Everything outside the
carriageway ``|v - v_mid| <= half_road`` is raised (sidewalks, lots), except the
carriageways of the side streets ``crosses`` (``CrossStreet``: straight, meeting
the main road at u under any angle, on both sides or one side only, a T-junction).

Ray casting is analytic: a ray meets the road plane and the raised plane at
known ranges; if neither lands on its own region, the ray strikes the kerb
face between them, found by bisection. One fixed-point step then adds the
roughness. Reflectivity: asphalt, concrete, painted markings (lane lines and
zebra stripes), which the intensity channel shows as in real scans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SURF_ROAD, SURF_SIDEWALK, SURF_KERB = 0, 1, 2
KERB_BISECTION_STEPS = 10  # kerb-face range error <= (range span) / 2**10, ~mm
MARKING_HALF_WIDTH = 0.075  # m; lane lines are 15 cm wide
ZEBRA_PERIOD = 1.0  # m; 0.5 m paint, 0.5 m gap


@dataclass(frozen=True)
class CrossStreet:
    """A straight side street: it crosses the main road's centre line (v = v_mid) at
    ``u``, ``half`` m of carriageway each side of its centre line, turned by ``angle``
    (rad, CCW) from the main road's direction there; ``side`` 0: both sides of the main
    road, +1 / -1: only to its left / right (a T-junction)."""

    u: float
    half: float
    angle: float
    side: int = 0


@dataclass
class GroundModel:
    """Parameters of the ground surface (see the module docstring for the frames)."""

    z0: float = -1.73
    slope: tuple[float, float] = (0.0, 0.0)
    road_yaw: float = 0.0
    road_curv: float = 0.0  # 1/m; |road_curv| * |v| must stay < 1 where the road matters
    v_mid: float = 0.0
    half_road: float = 1e9  # default: no sidewalks, a plain plane
    kerb_height: float = 0.12
    crosses: list[CrossStreet] = field(default_factory=list)
    rough_amp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rough_k: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rough_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refl_road: float = 0.18
    refl_sidewalk: float = 0.3
    refl_marking: float = 0.7
    # Lane lines: lateral positions v (road frame), and dash pattern (dash, gap) in m;
    # gap 0 is a solid line.
    lines_v: list[float] = field(default_factory=list)
    lines_dash: list[tuple[float, float]] = field(default_factory=list)
    # Zebra crossings on the main road: (u centre, half length along u).
    crossings: list[tuple[float, float]] = field(default_factory=list)

    # --- frames ---------------------------------------------------------------------
    def to_road(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR (x, y) -> road frame (u, v), any shape."""
        c, sn = np.cos(self.road_yaw), np.sin(self.road_yaw)
        a, b = c * x + sn * y, -sn * x + c * y  # along / across the line's tangent at u = 0
        k = self.road_curv
        if k == 0.0:
            return a, b
        s, r = np.sign(k), 1.0 / abs(k)  # arc of radius r, its centre at b = s * r
        theta = np.arctan2(a, r - s * b)
        return r * theta, s * (r - np.hypot(a, s * b - r))

    def from_road(self, u, v):
        """Road frame (u, v) -> LiDAR (x, y), any shape."""
        k = self.road_curv
        if k == 0.0:
            a, b = u, v
        else:
            s, r = np.sign(k), 1.0 / abs(k)
            theta, rho = np.asarray(u) / r, r - s * np.asarray(v)
            a, b = rho * np.sin(theta), s * (r - rho * np.cos(theta))
        c, sn = np.cos(self.road_yaw), np.sin(self.road_yaw)
        return c * a - sn * b, sn * a + c * b

    def road_heading(self, u):
        """Yaw (LiDAR frame, CCW from +x) of the main road's direction at arc length u."""
        return self.road_yaw + self.road_curv * np.asarray(u)

    def cross_frame(self, cross: CrossStreet, x, y):
        """LiDAR (x, y) -> (along, across) the side street ``cross``, metres, from the
        point where its centre line meets the main road's centre line."""
        px, py = self.from_road(cross.u, self.v_mid)
        phi = float(self.road_heading(cross.u)) + cross.angle
        dx, dy = np.asarray(x) - px, np.asarray(y) - py
        return np.cos(phi) * dx + np.sin(phi) * dy, -np.sin(phi) * dx + np.cos(phi) * dy

    def in_cross(self, x, y, margin: float = 0.0) -> np.ndarray:
        """True on a side street's carriageway (grown by ``margin`` m), any shape."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        out = np.zeros(np.broadcast(x, y).shape, bool)
        if not self.crosses:
            return out
        _, v = self.to_road(x, y)
        for cr in self.crosses:
            _, n = self.cross_frame(cr, x, y)
            on = np.abs(n) < cr.half + margin
            if cr.side:
                on &= cr.side * (v - self.v_mid) > -margin
            out |= on
        return out

    # --- surface --------------------------------------------------------------------
    def raised(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the surface is at kerb height (sidewalks, lots)."""
        _, v = self.to_road(x, y)
        out = np.abs(v - self.v_mid) > self.half_road
        if self.crosses:
            out &= ~self.in_cross(x, y)
        return out

    def roughness(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.zeros(np.shape(x))
        for a, (kx, ky), ph in zip(self.rough_amp, self.rough_k, self.rough_phase):
            r = r + a * np.sin(kx * x + ky * y + ph)
        return r

    def height(self, x, y, rough: bool = False) -> np.ndarray:
        """Ground height z at (x, y) (kerb included; roughness if ``rough``)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = self.z0 + self.slope[0] * x + self.slope[1] * y
        z = z + self.kerb_height * self.raised(x, y)
        if rough:
            z = z + self.roughness(x, y)
        return z

    def reflectivity(self, x: np.ndarray, y: np.ndarray, surface: np.ndarray) -> np.ndarray:
        refl = np.where(surface == SURF_ROAD, self.refl_road, self.refl_sidewalk)
        road = surface == SURF_ROAD
        if not road.any():
            return refl
        u, v = self.to_road(x, y)
        on_main = ~self.in_cross(x, y)
        paint = np.zeros_like(road)
        for v_line, (dash, gap) in zip(self.lines_v, self.lines_dash):
            on = np.abs(v - v_line) < MARKING_HALF_WIDTH
            if gap > 0:
                on &= np.mod(u, dash + gap) < dash
            paint |= on
        paint &= on_main
        for u_c, half in self.crossings:
            stripe = (np.abs(u - u_c) < half) & (np.mod(v, ZEBRA_PERIOD) < ZEBRA_PERIOD / 2)
            paint |= stripe
        return np.where(road & paint, self.refl_marking, refl)

    # --- ray casting ----------------------------------------------------------------
    def cast(self, d: np.ndarray, max_range: float):
        """Ranges of R rays from the origin to the ground.

        Args:
            d: (R,3) unit directions (LiDAR frame).
            max_range: hits farther than this are misses.
        Returns:
            ``t`` (R,) range (``inf``: no hit), ``cos`` (R,) incidence cosine,
            ``surface`` (R,) int8 (SURF_*), ``refl`` (R,) reflectivity.
        """
        sx, sy = self.slope
        denom = d[:, 2] - sx * d[:, 0] - sy * d[:, 1]
        down = denom < -1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            t_road = np.where(down, self.z0 / denom, np.inf)
            t_side = np.where(down, (self.z0 + self.kerb_height) / denom, np.inf)
        t = np.full(d.shape[0], np.inf)
        surface = np.zeros(d.shape[0], np.int8)
        idx = np.nonzero(down & (t_side <= max_range + 1.0))[0]
        ps = d[idx] * t_side[idx, None]
        on_side = self.raised(ps[:, 0], ps[:, 1])
        t[idx[on_side]] = t_side[idx[on_side]]
        surface[idx[on_side]] = SURF_SIDEWALK
        rest = idx[~on_side]
        pr = d[rest] * t_road[rest, None]
        on_road = ~self.raised(pr[:, 0], pr[:, 1])
        t[rest[on_road]] = t_road[rest[on_road]]
        kerb = rest[~on_road]
        cos = np.abs(denom) / np.sqrt(1.0 + sx * sx + sy * sy)
        if kerb.size:
            lo, hi = t_side[kerb].copy(), t_road[kerb].copy()
            dk = d[kerb]
            for _ in range(KERB_BISECTION_STEPS):
                mid = 0.5 * (lo + hi)
                pm = dk * mid[:, None]
                up = self.raised(pm[:, 0], pm[:, 1])
                hi = np.where(up, mid, hi)
                lo = np.where(up, lo, mid)
            t[kerb] = hi
            surface[kerb] = SURF_KERB
            # Kerb faces are vertical; their normal is the main road's v direction there,
            # or (a side street's kerb) the side street's normal.
            p_lo, p_hi = dk * lo[:, None], dk * hi[:, None]
            u_lo, v_lo = self.to_road(p_lo[:, 0], p_lo[:, 1])
            _, v_hi = self.to_road(p_hi[:, 0], p_hi[:, 1])
            along_v = (np.abs(v_lo - self.v_mid) > self.half_road) != (
                np.abs(v_hi - self.v_mid) > self.half_road)
            yaw = self.road_heading(u_lo)
            dv = np.abs(-np.sin(yaw) * dk[:, 0] + np.cos(yaw) * dk[:, 1])
            dn = dv.copy()
            if self.crosses:
                best = np.full(kerb.size, np.inf)
                for cr in self.crosses:
                    _, n = self.cross_frame(cr, p_hi[:, 0], p_hi[:, 1])
                    gap = np.abs(np.abs(n) - cr.half)
                    phi = float(self.road_heading(cr.u)) + cr.angle
                    cn = np.abs(-np.sin(phi) * dk[:, 0] + np.cos(phi) * dk[:, 1])
                    dn = np.where(gap < best, cn, dn)
                    best = np.minimum(best, gap)
            cos[kerb] = np.where(along_v, dv, dn)
        flat = np.isfinite(t) & (surface != SURF_KERB)
        if self.rough_amp.size and flat.any():
            fi = np.nonzero(flat)[0]
            p = d[fi] * t[fi, None]
            t[fi] = t[fi] + self.roughness(p[:, 0], p[:, 1]) / denom[fi]
        t = np.where((t > 0) & (t <= max_range), t, np.inf)
        p = d * np.where(np.isfinite(t), t, 0.0)[:, None]
        refl = self.reflectivity(p[:, 0], p[:, 1], surface)
        return t, cos, surface, refl
