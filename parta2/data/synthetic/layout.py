"""Random street scenes: the world of one simulated frame.

The ego vehicle drives along a straight road (the road frame's u axis,
turned by a small random yaw from the LiDAR x axis) in right-hand traffic,
KITTI's German streets: 1-2 lanes each way, optional bike lane and parking
lanes, raised sidewalks, buildings along both sides with gaps and walls,
sometimes a cross street and a zebra crossing. Targets come first (so their
counts are controlled), clutter after (dropped where it would collide):

- parked cars along both kerbs (heading = the road's traffic direction on
  that side + small noise), with some Vans and Trucks among them;
- moving cars in every lane, both directions (and on the cross street);
- cyclists in the bike lane or at the lane edge, riding with the traffic;
- pedestrians on the sidewalks (mostly walking along them, some with any
  heading, some in pairs) and on the zebra crossing;
- clutter: buildings, walls, street lamps, sign posts, trees, bushes.

Only the random generator decides; a given generator state gives one scene.
"""

from __future__ import annotations

import numpy as np

import parta2.data.synthetic.objects as ob

from .ground import GroundModel
from .scene import Scene

SENSOR_HEIGHT = 1.73  # m, KITTI's HDL-64E above the road
U_MIN, U_MAX = -70.0, 100.0  # along-road extent of placed targets (m); clutter goes 10 m further
# Targets in the camera's view (labels per frame): at most IN_VIEW_MAX within a wedge a bit
# wider than the camera's +-40.7 deg (objects at its edge may be partly in the image), at
# least IN_VIEW_MIN well inside it (more moving cars are added until there are).
IN_VIEW_MAX, IN_VIEW_MIN = 25, 5
VIEW_WEDGE_WIDE, VIEW_WEDGE_NARROW = np.deg2rad(50.0), np.deg2rad(35.0)
VIEW_DEPTH = 70.0
BURY = 0.5  # m: buildings/walls reach this far below ground, so slopes leave no gap


def _ground(rng: np.random.Generator) -> GroundModel:
    n = 4
    wavelength = rng.uniform(1.5, 12.0, n)
    direction = rng.uniform(0.0, np.pi, n)
    k = np.stack([np.cos(direction), np.sin(direction)], 1) * (2 * np.pi / wavelength)[:, None]
    return GroundModel(
        z0=-SENSOR_HEIGHT + float(rng.uniform(-0.03, 0.03)),
        slope=(float(np.clip(rng.normal(0, 0.004), -0.01, 0.01)),
               float(np.clip(rng.normal(0, 0.004), -0.01, 0.01))),
        road_yaw=float(rng.uniform(-0.06, 0.06)),
        kerb_height=float(rng.uniform(0.1, 0.15)),
        rough_amp=rng.uniform(0.003, 0.01, n), rough_k=k, rough_phase=rng.uniform(0, 2 * np.pi, n),
        refl_road=float(rng.uniform(0.1, 0.22)), refl_sidewalk=float(rng.uniform(0.22, 0.38)),
        refl_marking=float(rng.uniform(0.6, 0.8)),
    )


class _Street:
    """Cross-section of the main road in the road frame (ego at v = 0)."""

    def __init__(self, rng: np.random.Generator, g: GroundModel):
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
        self.park_r = 2.2 if rng.random() < 0.8 else 0.0
        self.park_l = 2.2 if rng.random() < 0.7 else 0.0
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
        self.cross = None
        if rng.random() < 0.35:
            self.cross = (float(rng.uniform(15.0, 45.0)), float(rng.uniform(3.5, 5.0)))
            g.cross_u, g.cross_half = self.cross
        self.zebra = None
        if rng.random() < 0.4:
            u = float(rng.uniform(8.0, 35.0))
            if self.cross is None or abs(u - self.cross[0]) > self.cross[1] + 3.0:
                self.zebra = u
                g.crossings.append((u, 2.0))

    def in_cross(self, u: float, margin: float = 0.0) -> bool:
        return self.cross is not None and abs(u - self.cross[0]) < self.cross[1] + margin

    def near_zebra(self, u: float, margin: float) -> bool:
        return self.zebra is not None and abs(u - self.zebra) < 2.0 + margin


def _target_template(rng, weights: dict[str, float]):
    names = list(weights)
    p = np.array([weights[n] for n in names])
    name = names[int(rng.choice(len(names), p=p / p.sum()))]
    return ob.BUILDERS[name](rng)


def random_scene(rng: np.random.Generator) -> Scene:
    """A random street scene (see the module docstring)."""
    g = _ground(rng)
    st = _Street(rng, g)
    scene = Scene(g)
    psi = g.road_yaw

    in_view = {"wide": 0, "narrow": 0}

    def put(template, u, v, heading_road, clearance, z=None, check=True):
        x, y = g.from_road(u, v)
        az = abs(float(np.arctan2(y, x)))
        wide = template.target and 0.0 < x <= VIEW_DEPTH + 5.0 and az < VIEW_WEDGE_WIDE
        if wide and in_view["wide"] >= IN_VIEW_MAX:
            return None
        obj = scene.add(template, float(x), float(y), psi + heading_road, z=z,
                        clearance=clearance, check=check)
        if obj is not None and wide:
            in_view["wide"] += 1
            in_view["narrow"] += int(3.0 < x <= VIEW_DEPTH - 5.0 and az < VIEW_WEDGE_NARROW)
        return obj

    # Ego vehicle (a 4.8 m x 1.8 m estate car under the sensor): nothing goes there.
    scene.reserve(-0.3 * np.cos(psi), -0.3 * np.sin(psi), 5.2, 2.2, psi)

    # Parked vehicles along the kerbs.
    occ = float(rng.uniform(0.35, 0.8))
    for side, width, v_c, heading in ((1, st.park_r, st.v_r + 1.1, 0.0),
                                      (-1, st.park_l, st.v_l - 1.1, np.pi)):
        if width == 0.0:
            continue
        u = U_MIN + float(rng.uniform(0, 5))
        while u < U_MAX:
            if rng.random() < occ:
                t = _target_template(rng, {"Car": 0.88, "Van": 0.09, "Truck": 0.03})
                length = t.box_size[0]
                uc = u + length / 2
                if not (st.in_cross(uc, length / 2 + 2.0) or st.near_zebra(uc, length / 2 + 3.0)):
                    put(t, uc, v_c - side * 0.0 + float(rng.normal(0, 0.1)),
                        heading + float(rng.normal(0, 0.04)), 0.2)
                u += length + float(rng.uniform(0.5, 3.5))
            else:
                u += float(rng.uniform(3.0, 7.0))

    # Moving traffic in every lane, both directions.
    lanes = [(v, 0.0) for v in st.fwd_v] + [(v, np.pi) for v in st.back_v]
    for v, heading in lanes:
        u = U_MIN + float(rng.uniform(0, 30))
        while u < U_MAX:
            t = _target_template(rng, {"Car": 0.85, "Van": 0.1, "Truck": 0.05})
            put(t, u, v + float(rng.normal(0, 0.15)), heading + float(rng.normal(0, 0.015)), 0.5)
            u += t.box_size[0] + float(rng.uniform(12.0, 60.0))
    if st.cross is not None:
        for _ in range(int(rng.integers(0, 3))):
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            v = float(rng.uniform(st.v_l + 3.0, 45.0)) if rng.random() < 0.5 else float(
                rng.uniform(-45.0, st.v_r - 3.0))
            put(ob.car(rng), st.cross[0] - sgn * st.lw / 2, v, sgn * np.pi / 2, 0.5)

    # Cyclists with the traffic.
    for _ in range(int(rng.poisson(1.0))):
        u = float(rng.uniform(-30.0, 70.0))
        if rng.random() < 0.65:
            v = st.lanes_right - 0.75 if st.bike else st.lanes_right + 0.7
            heading = 0.0
        else:
            v, heading = st.lanes_left - 0.7, np.pi
        put(ob.cyclist(rng), u, v + float(rng.normal(0, 0.15)),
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
        put(ob.pedestrian(rng), u, v, heading, 0.1)
        if rng.random() < 0.3:
            put(ob.pedestrian(rng), u + float(rng.normal(0, 0.2)), v + 0.8 * float(
                rng.choice([-1, 1])), heading + float(rng.normal(0, 0.1)), 0.1)
    if st.zebra is not None:
        for _ in range(int(rng.poisson(1.5))):
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            put(ob.pedestrian(rng), st.zebra + float(rng.uniform(-1.5, 1.5)),
                float(rng.uniform(st.v_r, st.v_l)), sgn * np.pi / 2 + float(rng.normal(0, 0.15)),
                0.1)

    lane_v = [v for v, _ in lanes]
    for _ in range(100):  # top up sparse frames with traffic ahead
        if in_view["narrow"] >= IN_VIEW_MIN:
            break
        k = int(rng.integers(len(lane_v)))
        put(ob.car(rng), float(rng.uniform(8.0, 60.0)), lane_v[k] + float(rng.normal(0, 0.15)),
            lanes[k][1] + float(rng.normal(0, 0.015)), 0.5)

    _buildings(rng, scene, st, put)
    _street_furniture(rng, scene, st, put)
    return scene


def _buildings(rng, scene: Scene, st: _Street, put) -> None:
    g = scene.ground
    for side in (1, -1):
        front = st.v_r - st.walk_r if side == 1 else st.v_l + st.walk_l
        u = U_MIN - 20.0
        while u < U_MAX + 20.0:
            length = float(rng.uniform(8.0, 35.0))
            uc = u + length / 2
            if not st.in_cross(uc, length / 2 + 2.5):
                setback = float(rng.uniform(0.0, 3.0))
                depth = float(rng.uniform(8.0, 16.0))
                height = float(rng.uniform(3.5, 18.0))
                v = front - side * (setback + depth / 2)
                x, y = g.from_road(uc, v)
                z = float(g.height(x, y)) - BURY
                put(ob.building(length, depth, height + BURY, float(rng.uniform(0.15, 0.5))),
                    uc, v, 0.0, 0.0, z=z, check=False)
            u += length
            if rng.random() < 0.3:
                gap = float(rng.uniform(2.0, 10.0))
                if rng.random() < 0.5 and not st.in_cross(u + gap / 2, gap / 2 + 2.5):
                    v = front - side * 0.3
                    x, y = g.from_road(u + gap / 2, v)
                    z = float(g.height(x, y)) - BURY
                    put(ob.wall(gap, 0.25, float(rng.uniform(1.0, 2.5)) + BURY,
                                float(rng.uniform(0.2, 0.5))), u + gap / 2, v, 0.0, 0.0, z=z)
                u += gap


def _street_furniture(rng, scene: Scene, st: _Street, put) -> None:
    for side in (1, -1):
        kerb = st.v_r - 0.5 if side == 1 else st.v_l + 0.5
        walk = st.walk_r if side == 1 else st.walk_l
        u = U_MIN + float(rng.uniform(0, 20))
        while u < U_MAX + 10.0:  # lamps and signs at the kerb
            if not st.in_cross(u, 1.0):
                put(ob.pole(rng), u, kerb, 0.0 if side == 1 else np.pi, 0.1)
            u += float(rng.uniform(18.0, 35.0))
        if rng.random() < 0.6:  # a row of trees
            u = U_MIN + float(rng.uniform(0, 10))
            v = kerb - side * 0.5
            while u < U_MAX:
                if not st.in_cross(u, 3.0):
                    put(ob.tree(rng), u, v, 0.0, 0.2)
                u += float(rng.uniform(8.0, 16.0))
        for _ in range(int(rng.poisson(4))):  # bushes by the houses
            u = float(rng.uniform(U_MIN, U_MAX))
            v = kerb - side * (walk - 0.5)
            if not st.in_cross(u, 3.0):
                put(ob.bush(rng), u, v, float(rng.uniform(0, np.pi)), 0.1)
