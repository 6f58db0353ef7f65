"""Random street scenes: the world of one simulated frame.

The ego vehicle drives along a main road in right-hand traffic, KITTI's German
streets. The road (the road frame's u axis, see ``ground``) is straight or
curved (radius 70-700 m), and the ego car is not always aligned with it: mostly
within a few degrees, sometimes up to ~30 deg (changing lanes, turning). Its
cross-section: 1-2 lanes each way, an optional bike lane, parking lanes
(parallel, angled or perpendicular bays), raised sidewalks, buildings along both
sides with gaps and walls; up to two straight side streets meeting it at
60-120 deg (some only on one side: T-junctions), sometimes a zebra crossing, and
sometimes a car park behind one sidewalk. Targets come first (so their counts are
controlled), clutter after (dropped where it would collide):

- parked cars along both kerbs: parallel (heading = the side's traffic
  direction + small noise, some at 10-30 deg: pulling out or parked badly), or in
  angled (40-60 deg) or perpendicular bays, nose in or out; some Vans and Trucks;
- cars in the bays of a car park (perpendicular or angled rows, either way round);
- moving cars in every lane, both directions (some changing lanes), on the side
  streets both ways, and turning between the main road and a side street;
- cyclists in the bike lane or at the lane edge, riding with the traffic;
- pedestrians on the sidewalks (mostly walking along them, some with any
  heading, some in pairs) and on the zebra crossing;
- clutter: buildings, walls, street lamps, sign posts, trees, bushes.

So the labelled cars' headings cover the whole circle: most near the road's
direction (either way), a real share off-axis (``benchmarks/world_stats.py``
measures the mix). Only the random generator decides; a given generator state
gives one scene.
"""

from __future__ import annotations

import numpy as np

import parta2.data.synthetic.objects as ob

from .ground import CrossStreet, GroundModel
from .scene import Scene

SENSOR_HEIGHT = 1.73  # m, KITTI's HDL-64E above the road (Geiger et al., IJRR 2013)
U_MIN, U_MAX = -70.0, 100.0  # along-road extent of placed targets (m); clutter goes 10 m further
# Targets in the camera's view (labels per frame): at most IN_VIEW_MAX within a wedge a bit
# wider than the camera's +-40.7 deg (objects at its edge may be partly in the image), at
# least IN_VIEW_MIN well inside it (more moving cars are added until there are).
IN_VIEW_MAX, IN_VIEW_MIN = 25, 5
VIEW_WEDGE_WIDE, VIEW_WEDGE_NARROW = np.deg2rad(50.0), np.deg2rad(35.0)
VIEW_DEPTH = 70.0
BURY = 0.5  # m: buildings/walls reach this far below ground, so slopes leave no gap
# The scene mix (our choices; benchmarks/world_stats.py measures what they give):
P_CURVED, CURVE_RADIUS = 0.45, (70.0, 700.0)  # share of curved roads; radius (log-uniform)
P_EGO_OFF_AXIS, EGO_OFF_AXIS = 0.25, 0.5  # ego yaw to the road: N(0, 0.04) or U(+-0.5) rad
P_CROSS = (0.5, 0.25)  # first / second side street
P_LOT = 0.15  # a car park behind one sidewalk
PARKING_MODES = {"parallel": (0.8, 2.2), "angled": (0.12, 5.4), "perpendicular": (0.08, 5.2)}
P_PARKED_ASKEW, PARKED_ASKEW = 0.15, (np.deg2rad(10.0), np.deg2rad(30.0))


def _ground(rng: np.random.Generator) -> GroundModel:
    n = 4
    wavelength = rng.uniform(1.5, 12.0, n)
    direction = rng.uniform(0.0, np.pi, n)
    k = np.stack([np.cos(direction), np.sin(direction)], 1) * (2 * np.pi / wavelength)[:, None]
    off_axis = rng.random() < P_EGO_OFF_AXIS
    yaw_draw = (float(rng.uniform(-EGO_OFF_AXIS, EGO_OFF_AXIS)), float(rng.normal(0, 0.04)))
    curved = rng.random() < P_CURVED
    radius = float(np.exp(rng.uniform(*np.log(CURVE_RADIUS))))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    return GroundModel(
        z0=-SENSOR_HEIGHT + float(rng.uniform(-0.03, 0.03)),
        slope=(float(np.clip(rng.normal(0, 0.004), -0.01, 0.01)),
               float(np.clip(rng.normal(0, 0.004), -0.01, 0.01))),
        road_yaw=yaw_draw[0] if off_axis else yaw_draw[1],
        road_curv=sign / radius if curved else 0.0,
        kerb_height=float(rng.uniform(0.1, 0.15)),
        rough_amp=rng.uniform(0.003, 0.01, n), rough_k=k, rough_phase=rng.uniform(0, 2 * np.pi, n),
        refl_road=float(rng.uniform(0.1, 0.22)), refl_sidewalk=float(rng.uniform(0.22, 0.38)),
        refl_marking=float(rng.uniform(0.6, 0.8)),
    )


def _parking(rng) -> tuple[str, float]:
    names = list(PARKING_MODES)
    p = np.array([PARKING_MODES[n][0] for n in names])
    name = names[int(rng.choice(len(names), p=p / p.sum()))]
    return name, PARKING_MODES[name][1]


class _Street:
    """Cross-section of the main road in the road frame (ego at v = 0), side streets,
    zebra crossing and car park."""

    def __init__(self, rng: np.random.Generator, g: GroundModel):
        self.g = g
        self.lw = float(rng.uniform(3.0, 3.6))
        self.n_fwd = int(rng.choice([1, 2], p=[0.6, 0.4]))
        self.n_back = self.n_fwd
        ego_lane = int(rng.integers(self.n_fwd))  # 0 = rightmost forward lane
        self.fwd_v = [(j - ego_lane) * self.lw for j in range(self.n_fwd)]
        self.lanes_right = -ego_lane * self.lw - self.lw / 2
        self.centre = self.lanes_right + self.n_fwd * self.lw
        self.back_v = [self.centre + (k + 0.5) * self.lw for k in range(self.n_back)]
        self.lanes_left = self.centre + self.n_back * self.lw
        self.bike = 1.5 if rng.random() < 0.35 else 0.0
        self.mode_r, width_r = _parking(rng)
        self.mode_l, width_l = _parking(rng)
        self.park_r = width_r if rng.random() < 0.8 else 0.0
        self.park_l = width_l if rng.random() < 0.7 else 0.0
        self.v_r = self.lanes_right - self.bike - self.park_r
        self.v_l = self.lanes_left + self.park_l
        self.walk_r = float(rng.uniform(2.0, 4.5))
        self.walk_l = float(rng.uniform(2.0, 4.5))
        g.v_mid = (self.v_r + self.v_l) / 2
        g.half_road = (self.v_l - self.v_r) / 2
        dash = (3.0, 6.0)
        g.lines_v = [self.lanes_right + k * self.lw for k in range(1, self.n_fwd)]
        g.lines_v += [self.centre + k * self.lw for k in range(1, self.n_back)]
        g.lines_dash = [dash] * len(g.lines_v)
        g.lines_v.append(self.centre)
        g.lines_dash.append(dash if rng.random() < 0.5 else (1.0, 0.0))
        for v in (self.lanes_right, self.lanes_left):
            g.lines_v.append(v)
            g.lines_dash.append((1.0, 0.0))
        for p in P_CROSS:
            if rng.random() < p:
                u = float(rng.uniform(10.0, 55.0) if rng.random() < 0.75 else rng.uniform(-45, 10))
                side = int(rng.choice([0, 1, -1], p=[0.5, 0.25, 0.25]))
                cross = CrossStreet(u, float(rng.uniform(3.5, 5.0)),
                                    float(np.pi / 2 + rng.uniform(-0.5, 0.5)), side)
                if all(abs(u - c.u) > 25.0 for c in g.crosses):
                    g.crosses.append(cross)
        self.zebra = None
        if rng.random() < 0.4:
            u = float(rng.uniform(8.0, 35.0))
            if all(abs(u - c.u) > c.half / abs(np.sin(c.angle)) + 5.0 for c in g.crosses):
                self.zebra = u
                g.crossings.append((u, 2.0))
        self.lot = None  # (side +1 right / -1 left, u0, u1, depth)
        if rng.random() < P_LOT:
            u0 = float(rng.uniform(-30.0, 50.0))
            self.lot = (1 if rng.random() < 0.5 else -1, u0, u0 + float(rng.uniform(20.0, 40.0)),
                        float(rng.uniform(12.0, 17.0)))

    def front(self, side: int) -> float:
        """v of the outer edge of the sidewalk on ``side`` (+1 right, -1 left)."""
        return self.v_r - self.walk_r if side == 1 else self.v_l + self.walk_l

    def in_cross(self, u, v, margin: float = 0.0) -> bool:
        """Whether road-frame point(s) (u, v) lie on a side street (grown by ``margin``)."""
        x, y = self.g.from_road(np.asarray(u, float), np.asarray(v, float))
        return bool(np.any(self.g.in_cross(x, y, margin)))

    def near_zebra(self, u: float, margin: float) -> bool:
        return self.zebra is not None and abs(u - self.zebra) < 2.0 + margin

    def in_lot(self, side: int, u0: float, u1: float) -> bool:
        return self.lot is not None and self.lot[0] == side and u1 > self.lot[1] and u0 < self.lot[2]


def _target_template(rng, weights: dict[str, float]):
    names = list(weights)
    p = np.array([weights[n] for n in names])
    name = names[int(rng.choice(len(names), p=p / p.sum()))]
    return ob.BUILDERS[name](rng)


class _Placer:
    """Puts templates into the scene by LiDAR or road-frame pose, counting targets in view."""

    def __init__(self, scene: Scene):
        self.scene, self.g = scene, scene.ground
        self.wide = self.narrow = 0

    def xy(self, template, x, y, heading, clearance, z=None, check=True):
        """Place at LiDAR (x, y) with a LiDAR-frame heading; None if rejected."""
        az = abs(float(np.arctan2(y, x)))
        wide = template.target and 0.0 < x <= VIEW_DEPTH + 5.0 and az < VIEW_WEDGE_WIDE
        if wide and self.wide >= IN_VIEW_MAX:
            return None
        obj = self.scene.add(template, float(x), float(y), float(heading), z=z,
                             clearance=clearance, check=check)
        if obj is not None and wide:
            self.wide += 1
            self.narrow += int(3.0 < x <= VIEW_DEPTH - 5.0 and az < VIEW_WEDGE_NARROW)
        return obj

    def road(self, template, u, v, heading_road, clearance, z=None, check=True):
        """Place at road-frame (u, v), heading relative to the road's direction at u."""
        x, y = self.g.from_road(u, v)
        return self.xy(template, x, y, float(self.g.road_heading(u)) + heading_road,
                       clearance, z=z, check=check)

    def cross(self, template, cr: CrossStreet, s, n, heading_cross, clearance):
        """Place at (along s, across n) of side street ``cr``, heading relative to it."""
        px, py = self.g.from_road(cr.u, self.g.v_mid)
        phi = float(self.g.road_heading(cr.u)) + cr.angle
        c, sn = np.cos(phi), np.sin(phi)
        return self.xy(template, px + c * s - sn * n, py + sn * s + c * n, phi + heading_cross,
                       clearance)


def random_scene(rng: np.random.Generator) -> Scene:
    """A random street scene (see the module docstring)."""
    g = _ground(rng)
    st = _Street(rng, g)
    scene = Scene(g)
    put = _Placer(scene)

    # Ego vehicle (a 4.8 m x 1.8 m estate car under the sensor, along the LiDAR x axis).
    scene.reserve(-0.3, 0.0, 5.2, 2.2, 0.0)

    _kerb_parking(rng, st, put)
    _car_park(rng, st, put)
    _traffic(rng, st, put)

    # Cyclists with the traffic.
    for _ in range(int(rng.poisson(1.0))):
        u = float(rng.uniform(-30.0, 70.0))
        if rng.random() < 0.65:
            v = st.lanes_right - 0.75 if st.bike else st.lanes_right + 0.7
            heading = 0.0
        else:
            v, heading = st.lanes_left - 0.7, np.pi
        put.road(ob.cyclist(rng), u, v + float(rng.normal(0, 0.15)),
                 heading + float(rng.normal(0, 0.05)), 0.3)

    # Pedestrians on the sidewalks (some in pairs) and on the zebra crossing.
    for _ in range(int(rng.poisson(3.5))):
        right = rng.random() < 0.5
        lo, hi = ((st.v_r - st.walk_r + 0.4, st.v_r - 0.4) if right
                  else (st.v_l + 0.4, st.v_l + st.walk_l - 0.4))
        u, v = float(rng.uniform(-30.0, 70.0)), float(rng.uniform(lo, hi))
        if rng.random() < 0.65:
            heading = float(rng.choice([0.0, np.pi]) + rng.normal(0, 0.2))
        else:
            heading = float(rng.uniform(-np.pi, np.pi))
        put.road(ob.pedestrian(rng), u, v, heading, 0.1)
        if rng.random() < 0.3:
            put.road(ob.pedestrian(rng), u + float(rng.normal(0, 0.2)), v + 0.8 * float(
                rng.choice([-1, 1])), heading + float(rng.normal(0, 0.1)), 0.1)
    if st.zebra is not None:
        for _ in range(int(rng.poisson(1.5))):
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            put.road(ob.pedestrian(rng), st.zebra + float(rng.uniform(-1.5, 1.5)),
                     float(rng.uniform(st.v_r, st.v_l)),
                     sgn * np.pi / 2 + float(rng.normal(0, 0.15)), 0.1)

    lanes = [(v, 0.0) for v in st.fwd_v] + [(v, np.pi) for v in st.back_v]
    for _ in range(100):  # top up sparse frames with traffic ahead
        if put.narrow >= IN_VIEW_MIN:
            break
        v, heading = lanes[int(rng.integers(len(lanes)))]
        put.road(ob.car(rng), float(rng.uniform(8.0, 60.0)), v + float(rng.normal(0, 0.15)),
                 heading + float(rng.normal(0, 0.02)), 0.5)

    _buildings(rng, scene, st, put)
    _street_furniture(rng, st, put)
    return scene


def _kerb_parking(rng, st: _Street, put: _Placer) -> None:
    """Parked vehicles along both kerbs: parallel, angled or perpendicular bays."""
    occ = float(rng.uniform(0.35, 0.8))
    for side, width, mode in ((1, st.park_r, st.mode_r), (-1, st.park_l, st.mode_l)):
        if width == 0.0:
            continue
        v_c = (st.v_r + width / 2) if side == 1 else (st.v_l - width / 2)
        traffic = 0.0 if side == 1 else np.pi  # the direction of the nearest lane
        if mode == "angled":
            alpha = float(rng.uniform(np.deg2rad(40.0), np.deg2rad(60.0)))
        u = U_MIN + float(rng.uniform(0, 5))
        while u < U_MAX:
            if rng.random() >= occ:
                u += float(rng.uniform(3.0, 7.0))
                continue
            if mode == "parallel":
                t = _target_template(rng, {"Car": 0.88, "Van": 0.09, "Truck": 0.03})
                pitch = t.box_size[0]
                heading = traffic + float(rng.normal(0, 0.04))
                if rng.random() < P_PARKED_ASKEW:  # pulling out (nose to the lane) or askew
                    turn = float(rng.uniform(*PARKED_ASKEW))
                    heading += turn * (side if rng.random() < 0.75 else -side)
                v = v_c + float(rng.normal(0, 0.1))
            else:
                t = _target_template(rng, {"Car": 0.94, "Van": 0.06})
                # nose towards the kerb (to the right of the side's traffic direction)
                if mode == "angled":  # driven in along the traffic direction
                    heading = traffic - alpha
                    pitch = t.box_size[1] / np.sin(alpha) + 0.3
                else:  # perpendicular, nose in or (reversed in) out
                    heading = traffic - np.pi / 2 + (np.pi if rng.random() < 0.3 else 0.0)
                    pitch = t.box_size[1] + 0.3
                heading += float(rng.normal(0, 0.05))
                v = v_c + float(rng.normal(0, 0.15))
            uc = u + pitch / 2
            if not (st.in_cross(uc, v, pitch / 2 + 2.0) or st.near_zebra(uc, pitch / 2 + 3.0)):
                put.road(t, uc, v, heading, 0.2)
            u += pitch + float(rng.uniform(0.5, 3.5) if mode == "parallel" else rng.uniform(0.3, 1.2))


def _car_park(rng, st: _Street, put: _Placer) -> None:
    """Rows of bays behind one sidewalk: one row at its front, a second across an aisle."""
    if st.lot is None:
        return
    side, u0, u1, depth = st.lot
    front = st.front(side)
    angle = np.pi / 2 if rng.random() < 0.7 else float(rng.uniform(np.deg2rad(50), np.deg2rad(65)))
    occ = float(rng.uniform(0.4, 0.9))
    rows = [front - side * 2.8]
    if depth > 13.0:
        rows.append(front - side * (depth - 2.8))
    for row, v in enumerate(rows):
        # driven in from the aisle between the rows: the front row's noses point to the road
        # (+v on the right side, side = +1), the back row's away from it
        toward = side if row == 0 else -side
        pitch = 2.6 / np.sin(angle)
        u = u0 + pitch / 2
        while u < u1 - pitch / 2:
            if rng.random() < occ:
                heading = toward * angle + (np.pi if rng.random() < 0.35 else 0.0)
                put.road(_target_template(rng, {"Car": 0.93, "Van": 0.07}), u,
                         v + float(rng.normal(0, 0.1)), heading + float(rng.normal(0, 0.06)), 0.15)
            u += pitch


def _traffic(rng, st: _Street, put: _Placer) -> None:
    """Moving cars: every main-road lane both ways, side streets both ways, turning cars."""
    g = st.g
    lanes = [(v, 0.0) for v in st.fwd_v] + [(v, np.pi) for v in st.back_v]
    for v, heading in lanes:
        u = U_MIN + float(rng.uniform(0, 30))
        while u < U_MAX:
            t = _target_template(rng, {"Car": 0.85, "Van": 0.1, "Truck": 0.05})
            h = heading + float(rng.normal(0, 0.02))
            if rng.random() < 0.08:  # changing lanes
                h += float(rng.uniform(0.05, 0.25)) * float(rng.choice([-1.0, 1.0]))
            put.road(t, u, v + float(rng.normal(0, 0.15)), h, 0.5)
            u += t.box_size[0] + float(rng.uniform(12.0, 60.0))
    for cr in g.crosses:
        lw = min(st.lw, cr.half - 0.3)
        for _ in range(int(rng.integers(0, 4))):  # along the side street, either way
            sides = [1, -1] if cr.side == 0 else [cr.side]
            s_sign = sides[int(rng.integers(len(sides)))]
            # the side street's +s direction points to the main road's left (angle in (0, pi))
            s = s_sign * float(rng.uniform(g.half_road + 4.0, 50.0))
            away = rng.random() < 0.5
            put.cross(ob.car(rng), cr, s, -lw / 2 if away else lw / 2,
                      (0.0 if away else np.pi) + float(rng.normal(0, 0.03)), 0.5)
        for _ in range(int(rng.integers(0, 3))):  # turning at the junction
            v, main = lanes[int(rng.integers(len(lanes)))]
            target = cr.angle if rng.random() < 0.5 else cr.angle - np.pi
            f = float(rng.uniform(0.2, 0.8))
            dh = float(np.angle(np.exp(1j * (target - main))))
            u = cr.u + float(rng.uniform(-0.6, 0.6)) * cr.half
            put.road(ob.car(rng), u, v + float(rng.normal(0, 0.3)), main + f * dh, 0.4)


def _building_blocked(st: _Street, side: int, u0: float, u1: float, v0: float, v1: float) -> bool:
    us = np.linspace(u0, u1, max(int((u1 - u0) / 2.0) + 2, 2))
    uu, vv = np.meshgrid(us, [v0, (v0 + v1) / 2, v1])
    return st.in_cross(uu, vv, 2.5) or st.in_lot(side, u0, u1)


def _buildings(rng, scene: Scene, st: _Street, put: _Placer) -> None:
    g = scene.ground
    # On a curve a straight facade leaves the kerb line by length^2 / (8 R): keep it < 0.5 m.
    max_len = 35.0 if g.road_curv == 0.0 else float(np.clip(np.sqrt(4.0 / abs(g.road_curv)),
                                                             6.0, 35.0))
    for side in (1, -1):
        front = st.front(side)
        u = U_MIN - 20.0
        while u < U_MAX + 20.0:
            length = float(rng.uniform(min(8.0, max_len), max_len))
            uc = u + length / 2
            setback = float(rng.uniform(0.0, 3.0))
            depth = float(rng.uniform(8.0, 16.0))
            height = float(rng.uniform(3.5, 18.0))
            v = front - side * (setback + depth / 2)
            if not _building_blocked(st, side, u, u + length, front - side * setback,
                                     front - side * (setback + depth)):
                x, y = g.from_road(uc, v)
                z = float(g.height(x, y)) - BURY
                put.road(ob.building(length, depth, height + BURY, float(rng.uniform(0.15, 0.5))),
                         uc, v, 0.0, 0.0, z=z, check=False)
            u += length
            if rng.random() < 0.3:
                gap = float(rng.uniform(2.0, 10.0))
                v = front - side * 0.3
                if rng.random() < 0.5 and not _building_blocked(st, side, u, u + gap, v, v):
                    x, y = g.from_road(u + gap / 2, v)
                    z = float(g.height(x, y)) - BURY
                    put.road(ob.wall(gap, 0.25, float(rng.uniform(1.0, 2.5)) + BURY,
                                     float(rng.uniform(0.2, 0.5))), u + gap / 2, v, 0.0, 0.0, z=z)
                u += gap


def _street_furniture(rng, st: _Street, put: _Placer) -> None:
    for side in (1, -1):
        kerb = st.v_r - 0.5 if side == 1 else st.v_l + 0.5
        walk = st.walk_r if side == 1 else st.walk_l
        u = U_MIN + float(rng.uniform(0, 20))
        while u < U_MAX + 10.0:  # lamps and signs at the kerb
            if not st.in_cross(u, kerb, 1.0):
                put.road(ob.pole(rng), u, kerb, 0.0 if side == 1 else np.pi, 0.1)
            u += float(rng.uniform(18.0, 35.0))
        if rng.random() < 0.6:  # a row of trees
            u = U_MIN + float(rng.uniform(0, 10))
            v = kerb - side * 0.5
            while u < U_MAX:
                if not st.in_cross(u, v, 3.0):
                    put.road(ob.tree(rng), u, v, 0.0, 0.2)
                u += float(rng.uniform(8.0, 16.0))
        for _ in range(int(rng.poisson(4))):  # bushes by the houses
            u = float(rng.uniform(U_MIN, U_MAX))
            v = kerb - side * (walk - 0.5)
            if not st.in_cross(u, v, 3.0):
                put.road(ob.bush(rng), u, v, float(rng.uniform(0, np.pi)), 0.1)
