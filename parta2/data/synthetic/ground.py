"""The ground of the simulated world: a gently sloped, rough surface with kerbs.

LiDAR frame (x forward, y left, z up, metres, sensor at the origin). The
ground is the plane ``z = z0 + sx * x + sy * y`` (``z0`` about -1.73 m: the
HDL-64E of KITTI sits 1.73 m above the road), raised by the kerb height on
sidewalks, plus a small roughness ``r(x, y)`` (a sum of a few sinusoids, a
few centimetres). Roads are described in the *road frame* ``(u, v)``: the
LiDAR frame turned by ``road_yaw`` about z, u along the main road, v to its
left. Everything outside the carriageway ``|v - v_mid| <= half_road`` is
raised (sidewalks, lots), except the carriageway of an optional cross street
``|u - cross_u| <= cross_half``.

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


@dataclass
class GroundModel:
    """Parameters of the ground surface (see the module docstring for the frames)."""

    z0: float = -1.73
    slope: tuple[float, float] = (0.0, 0.0)
    road_yaw: float = 0.0
    v_mid: float = 0.0
    half_road: float = 1e9  # default: no sidewalks, a plain plane
    kerb_height: float = 0.12
    cross_u: float | None = None
    cross_half: float = 0.0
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
    def to_road(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.road_yaw), np.sin(self.road_yaw)
        return c * x + s * y, -s * x + c * y

    def from_road(self, u, v):
        c, s = np.cos(self.road_yaw), np.sin(self.road_yaw)
        return c * u - s * v, s * u + c * v

    # --- surface --------------------------------------------------------------------
    def raised(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the surface is at kerb height (sidewalks, lots)."""
        u, v = self.to_road(x, y)
        out = np.abs(v - self.v_mid) > self.half_road
        if self.cross_u is not None:
            out &= np.abs(u - self.cross_u) > self.cross_half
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
        on_main = np.ones_like(road) if self.cross_u is None else (
            np.abs(u - self.cross_u) > self.cross_half)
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
            # Kerb faces are vertical; their normal is along v or (cross street) along u.
            c, s = np.cos(self.road_yaw), np.sin(self.road_yaw)
            du = np.abs(c * dk[:, 0] + s * dk[:, 1])
            dv = np.abs(-s * dk[:, 0] + c * dk[:, 1])
            p_lo, p_hi = dk * lo[:, None], dk * hi[:, None]
            _, v_lo = self.to_road(p_lo[:, 0], p_lo[:, 1])
            _, v_hi = self.to_road(p_hi[:, 0], p_hi[:, 1])
            along_v = (np.abs(v_lo - self.v_mid) > self.half_road) != (
                np.abs(v_hi - self.v_mid) > self.half_road)
            cos[kerb] = np.where(along_v, dv, du)
        flat = np.isfinite(t) & (surface != SURF_KERB)
        if self.rough_amp.size and flat.any():
            fi = np.nonzero(flat)[0]
            p = d[fi] * t[fi, None]
            t[fi] = t[fi] + self.roughness(p[:, 0], p[:, 1]) / denom[fi]
        t = np.where((t > 0) & (t <= max_range), t, np.inf)
        p = d * np.where(np.isfinite(t), t, 0.0)[:, None]
        refl = self.reflectivity(p[:, 0], p[:, 1], surface)
        return t, cos, surface, refl
