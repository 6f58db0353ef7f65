"""A ray-casting model of the Velodyne HDL-64E of KITTI, vectorised in numpy.

The sensor sits at the LiDAR origin (x forward, y left, z up; the road is
about 1.73 m below). It fires ``beams`` lasers (64: +2.0 deg to -8.33 deg in
1/3 deg steps and -8.83 deg to -24.9 deg in ~1/2 deg steps, the HDL-64E's
two blocks) at ``columns`` azimuths (2083: 0.1728 deg, the 10 Hz spacing), so
R = beams x columns rays (133 312 for 64 beams) cover the full 360 degrees.

Casting avoids testing every ray against every primitive: each primitive's
angular footprint (azimuth and elevation interval, see
``primitives.angular_footprint``) selects the rectangle of (beam, column)
indices that can hit it, and only those (ray, primitive) pairs are tested, in
chunks of at most ``PAIR_CHUNK`` pairs to bound memory. The nearest hit per
ray wins (objects against the analytic ground of ``ground.GroundModel``).

The return model: Gaussian range noise (sigma 2 cm, the HDL-64E's spec,
truncated at 2 sigma so points stay inside the 5 cm label margin),
random dropout (a base rate, a per-material rate for glass, a
range-dependent rate that grows for dark far surfaces, and an incidence-dependent
rate that grows at grazing angles, ``grazing_dropout * (1 - cos)^4``: far road and
faces seen edge-on return less), and intensity =
reflectivity x (0.3 + 0.7 cos(incidence)) with multiplicative noise, clipped
to [0, 1] and quantised to 0.01 as in KITTI's files.

Shapes: R rays, K pairs, N returned points, P primitives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ground import GroundModel
from .primitives import PrimitiveSet, angular_footprint, intersect, local_origin

PAIR_CHUNK = 400_000  # (ray, primitive) pairs per vectorised batch: ~60 MB of temporaries
HDL64_UPPER = np.linspace(2.0, -8.33, 32)  # deg, upper block (1/3 deg spacing)
HDL64_LOWER = np.linspace(-8.83, -24.9, 32)  # deg, lower block (~1/2 deg spacing)


def hdl64_elevations(beams: int = 64) -> np.ndarray:
    """Beam elevations in radians, (beams,), descending (beam 0 is the highest).

    64 gives the HDL-64E pattern; other counts resample that pattern evenly
    by laser index (32 takes every other laser), keeping its density profile.
    """
    if beams < 1:
        raise ValueError(f"beams must be >= 1, got {beams}")
    pattern = np.concatenate([HDL64_UPPER, HDL64_LOWER])
    if beams == 64:
        deg = pattern
    elif beams == 1:
        deg = np.array([0.0])
    else:
        deg = np.interp(np.linspace(0, 63, beams), np.arange(64), pattern)
    return np.deg2rad(deg)


@dataclass(frozen=True)
class LidarConfig:
    """Sensor parameters (defaults: KITTI's HDL-64E)."""

    beams: int = 64
    columns: int = 2083
    max_range: float = 120.0
    range_noise: float = 0.02  # m, sigma
    noise_clip: float = 2.0  # Gaussian truncated at this many sigma (inside the label margin)
    dropout: float = 0.03  # base probability of no return
    far_dropout: float = 0.35  # extra no-return probability at max range for a black surface
    grazing_dropout: float = 0.1  # extra no-return probability at 90 deg incidence
    intensity_noise: float = 0.1  # relative sigma


@dataclass
class Scan:
    """The result of one sweep.

    Per ray (R,): ``depth`` nearest primitive range (``inf`` none) and
    ``winner`` its primitive index (-1 none), ignoring the ground;
    ``ray_dir`` (R,3) unit directions.
    Hits (H,): every (ray, primitive) intersection within range, before
    occlusion: ``hit_ray``, ``hit_prim``, ``hit_t``.
    Points (N,): ``points`` (N,4) float32 x, y, z, intensity; ``point_ray``
    (N,) their ray index; ``point_prim`` (N,) the primitive hit, -1 for the
    ground.
    """

    depth: np.ndarray
    winner: np.ndarray
    ray_dir: np.ndarray
    hit_ray: np.ndarray
    hit_prim: np.ndarray
    hit_t: np.ndarray
    points: np.ndarray
    point_ray: np.ndarray
    point_prim: np.ndarray


class Lidar:
    """Ray directions for a config; ``scan`` casts them into a world."""

    def __init__(self, config: LidarConfig | None = None):
        self.config = config or LidarConfig()
        cfg = self.config
        self.elevation = hdl64_elevations(cfg.beams)  # (B,) descending
        step = 2.0 * np.pi / cfg.columns
        self.azimuth = -np.pi + (np.arange(cfg.columns) + 0.5) * step  # (C,)
        self.az_step = step
        self.cos_el, self.sin_el = np.cos(self.elevation), np.sin(self.elevation)
        self.cos_az, self.sin_az = np.cos(self.azimuth), np.sin(self.azimuth)
        ce = np.repeat(self.cos_el, cfg.columns)
        self.ray_dir = np.stack(
            [ce * np.tile(self.cos_az, cfg.beams), ce * np.tile(self.sin_az, cfg.beams),
             np.repeat(self.sin_el, cfg.columns)], axis=1)  # (R,3), ray = beam * C + column

    @property
    def num_rays(self) -> int:
        return self.config.beams * self.config.columns

    # --- geometry -------------------------------------------------------------------
    def _ray_ranges(self, prims: PrimitiveSet):
        """Per primitive: first column, column count, first beam, beam count (P,) each."""
        cfg = self.config
        az_lo, az_hi, el_lo, el_hi, d_min = angular_footprint(prims)
        eps = 1e-9
        j0 = np.ceil((az_lo + np.pi) / self.az_step - 0.5 - eps).astype(np.int64)
        j1 = np.floor((az_hi + np.pi) / self.az_step - 0.5 + eps).astype(np.int64)
        nc = np.clip(j1 - j0 + 1, 0, cfg.columns)
        full = (az_hi - az_lo) >= 2.0 * np.pi - eps
        j0 = np.where(full, 0, j0)
        nc = np.where(full, cfg.columns, nc)
        neg = -self.elevation  # ascending
        b0 = np.searchsorted(neg, -el_hi, side="left")
        b1 = np.searchsorted(neg, -el_lo, side="right") - 1
        nb = np.maximum(b1 - b0 + 1, 0)
        far = d_min > cfg.max_range
        nc = np.where(far, 0, nc)
        return j0 % cfg.columns, nc, b0, nb

    def intersect_all(self, prims: PrimitiveSet):
        """Every (ray, primitive) hit within range: ``(ray (H,), prim (H,), t (H,), cos (H,))``."""
        cfg = self.config
        out_ray, out_prim, out_t, out_cos = [], [], [], []
        if len(prims) == 0:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0), np.zeros(0)
        j0, nc, b0, nb = self._ray_ranges(prims)
        counts = nc * nb
        origin = local_origin(prims.center, prims.yaw)
        cyaw, syaw = np.cos(prims.yaw), np.sin(prims.yaw)
        for kind in np.unique(prims.kind):
            sel = np.nonzero((prims.kind == kind) & (counts > 0))[0]
            if sel.size == 0:
                continue
            csum = np.cumsum(counts[sel])
            # Split the primitives of this kind into chunks of <= PAIR_CHUNK pairs.
            bounds = np.searchsorted(csum, np.arange(PAIR_CHUNK, csum[-1], PAIR_CHUNK), "left")
            for chunk in np.split(sel, np.unique(bounds + 1)):
                if chunk.size == 0:
                    continue
                pc = counts[chunk]
                pid = np.repeat(chunk, pc)  # (K,)
                k = np.arange(pid.size) - np.repeat(np.cumsum(pc) - pc, pc)
                nbp = nb[pid]
                col = (j0[pid] + k // nbp) % cfg.columns
                beam = b0[pid] + k % nbp
                ce = self.cos_el[beam]
                dwx = ce * self.cos_az[col]
                dwy = ce * self.sin_az[col]
                cy, sy = cyaw[pid], syaw[pid]
                d = np.stack([cy * dwx + sy * dwy, -sy * dwx + cy * dwy, self.sin_el[beam]], 1)
                t, cos = intersect(int(kind), origin[pid], d, prims.half[pid])
                hit = t <= cfg.max_range
                out_ray.append((beam * cfg.columns + col)[hit])
                out_prim.append(pid[hit])
                out_t.append(t[hit])
                out_cos.append(cos[hit])
        if not out_ray:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0), np.zeros(0)
        return (np.concatenate(out_ray), np.concatenate(out_prim), np.concatenate(out_t),
                np.concatenate(out_cos))

    # --- the sweep ------------------------------------------------------------------
    def scan(self, prims: PrimitiveSet, ground: GroundModel | None,
             rng: np.random.Generator) -> Scan:
        """Cast all rays into the primitives and the ground; apply the return model."""
        cfg = self.config
        R = self.num_rays
        hit_ray, hit_prim, hit_t, hit_cos = self.intersect_all(prims)
        depth = np.full(R, np.inf)
        np.minimum.at(depth, hit_ray, hit_t)
        win = hit_t == depth[hit_ray]
        winner = np.full(R, -1, np.int64)
        winner[hit_ray[win]] = hit_prim[win]
        cos = np.zeros(R)
        cos[hit_ray[win]] = hit_cos[win]
        refl = np.zeros(R)
        hit_any = winner >= 0
        refl[hit_any] = prims.reflectivity[winner[hit_any]]
        extra_drop = np.zeros(R)
        extra_drop[hit_any] = prims.dropout[winner[hit_any]]
        t = depth.copy()
        prim_of_ray = winner.copy()
        if ground is not None:
            tg, cg, _, rg = ground.cast(self.ray_dir, cfg.max_range)
            g = tg < depth
            t[g], cos[g], refl[g], extra_drop[g] = tg[g], cg[g], rg[g], 0.0
            prim_of_ray[g] = -1
        # Fixed-size random draws keep the stream independent of the scene content.
        noise = rng.normal(0.0, 1.0, R)  # truncated normal: tails redrawn uniformly
        redraw = rng.uniform(-cfg.noise_clip, cfg.noise_clip, R)
        noise = np.where(np.abs(noise) > cfg.noise_clip, redraw, noise) * cfg.range_noise
        u_drop = rng.random(R)
        i_noise = rng.normal(0.0, cfg.intensity_noise, R)
        valid = np.isfinite(t)
        t_safe = np.where(valid, t, 0.0)
        p_drop = cfg.dropout + extra_drop + cfg.far_dropout * (t_safe / cfg.max_range) ** 2 * (
            1.0 - refl) + cfg.grazing_dropout * (1.0 - cos) ** 4
        t_noisy = t_safe + noise
        keep = valid & (u_drop >= p_drop) & (t_noisy > 0.0) & (t_noisy <= cfg.max_range)
        idx = np.nonzero(keep)[0]
        xyz = self.ray_dir[idx] * t_noisy[idx, None]
        inten = refl[idx] * (0.3 + 0.7 * cos[idx]) * (1.0 + i_noise[idx])
        inten = np.round(np.clip(inten, 0.0, 0.99), 2)
        points = np.concatenate([xyz, inten[:, None]], axis=1).astype(np.float32)
        return Scan(depth=depth, winner=winner, ray_dir=self.ray_dir, hit_ray=hit_ray,
                    hit_prim=hit_prim, hit_t=hit_t, points=points, point_ray=idx,
                    point_prim=prim_of_ray[idx])
