"""The simulated world's statistics (issue #25): object sizes, car bodies, headings."""

from __future__ import annotations

import numpy as np
import pytest

from parta2.data.synthetic import GroundModel, Scene, simulate_scene
from parta2.data.synthetic import objects as ob


def _truncated_normal_std(mean, std, lo, hi):
    """The std of a normal truncated to [lo, hi], by quadrature on a fine grid."""
    x = np.linspace(lo, hi, 200_001)
    p = np.exp(-0.5 * ((x - mean) / std) ** 2)
    p /= p.sum()
    m = (p * x).sum()
    return float(np.sqrt((p * (x - m) ** 2).sum())), float(m)


@pytest.mark.parametrize("name", ["Car", "Pedestrian", "Cyclist"])
def test_label_sizes_follow_the_configured_distribution(name):
    """Means and spreads of the template boxes match the truncated normals of SIZE_STATS
    (so a detector must learn sizes: the spread is not clipped away)."""
    rng = np.random.default_rng(5)
    sizes = np.array([ob.BUILDERS[name](rng).box_size for _ in range(1500)])
    for k, (m, s, lo, hi) in enumerate(ob.SIZE_STATS[name]):
        want_std, want_mean = _truncated_normal_std(m, s, lo, hi)
        assert want_std > 0.85 * s  # the truncation keeps most of the published spread
        got = sizes[:, k]
        assert abs(got.mean() - want_mean) < 4 * want_std / np.sqrt(len(got)) + 0.01
        assert got.std() == pytest.approx(want_std, rel=0.08)
        assert got.min() >= lo - 0.02 and got.max() <= hi + 0.02


def test_car_size_statistics_are_kittis():
    """The Car row is KITTI's published car statistics (module docstring)."""
    (ml, sl, *_), (mw, sw, *_), (mh, sh, *_) = ob.SIZE_STATS["Car"]
    assert (ml, sl, mw, sw, mh, sh) == (3.88, 0.43, 1.63, 0.10, 1.52, 0.13)


def test_body_types_occur_and_do_not_tell_the_size():
    """Every body type occurs; the size is drawn before (and independently of) the body."""
    rng = np.random.default_rng(7)
    counts = dict.fromkeys(ob.CAR_BODIES, 0)
    for _ in range(400):
        state = rng.bit_generator.state
        size = ob.sample_size("Car", rng)
        rng.bit_generator.state = state
        t = ob.car(rng)
        counts[t.variant] += 1
        assert np.allclose(t.box_size, size, atol=1e-9)
        for body in ob.CAR_BODIES:  # the same draws with any body give the same box
            other = np.random.default_rng()
            other.bit_generator.state = state
            assert np.allclose(ob.car(other, body=body).box_size, size, atol=1e-9)
    assert min(counts.values()) >= 20, counts


def _inside_share(template, heading, margin=0.1):
    """Share of an object's returns more than ``margin`` inside its label box's nearest
    side or top face (the object alone on flat ground, 9 m ahead and 3 m left)."""
    scene = Scene(GroundModel(z0=-1.73))
    obj = scene.add(template, 9.0, 3.0, heading)
    frame = simulate_scene(scene, seed=0)
    pts = frame.points[frame.point_owner == scene.objects.index(obj), :3].astype(np.float64)
    assert len(pts) > 300
    x, y, z, dx, dy, dz, yaw = obj.box
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * (pts[:, 0] - x) + s * (pts[:, 1] - y)
    ly = -s * (pts[:, 0] - x) + c * (pts[:, 1] - y)
    to_face = np.min(np.stack([dx / 2 - np.abs(lx), dy / 2 - np.abs(ly), dz / 2 - (pts[:, 2] - z)]),
                     axis=0)
    return float((to_face > margin).mean())


@pytest.mark.parametrize("heading", [0.6, 0.6 + np.pi, 2.0])
def test_car_points_are_not_all_on_the_box_faces(heading):
    """A car is not a box: many of its returns lie well inside its label box (bonnet,
    windscreen, cabin inset, wheels under the body), from the front, the back, the side."""
    b = ob._Builder("Car")
    b.box((-2.05, -0.8, 0.0), (2.05, 0.8, 1.43), 0.3)
    assert _inside_share(b.build(ob.LABEL_MARGIN), heading) < 0.02  # a box car: none
    for body in ob.CAR_BODIES:
        car = ob.car(np.random.default_rng(1), size=(4.2, 1.7, 1.5), body=body)
        assert _inside_share(car, heading) > 0.15, body



def _bright_returns(template, heading, threshold=0.7):
    """Returns brighter than ``threshold`` of an object alone on flat ground 15 m ahead
    (heading 0: seen from behind; pi: from the front)."""
    scene = Scene(GroundModel(z0=-1.73))
    obj = scene.add(template, 15.0, 0.0, heading)
    frame = simulate_scene(scene, seed=0)
    own = frame.point_owner == scene.objects.index(obj)
    assert own.sum() > 200
    return int((frame.points[own, 3] > threshold).sum())


@pytest.mark.parametrize("name", ["Car", "Van", "Truck"])
def test_rear_reflectors_tell_the_back_from_the_front(name):
    """Rear: number plate and two lamp reflectors; front: the plate alone. So the rear shows
    clearly more bright returns than the front (a front/back cue in the intensity), and both
    show some (paint never returns above 0.7)."""
    bodies = ob.CAR_BODIES if name == "Car" else ("",)
    for body in bodies:
        kw = {"body": body} if body else {}
        t = ob.BUILDERS[name](np.random.default_rng(1), **kw)
        assert t.reflectivity[t.reflectivity < ob.RETRO_REFLECTIVITY].max() < 0.7
        rear, front = _bright_returns(t, 0.0), _bright_returns(t, np.pi)
        assert front > 0, body
        assert rear >= 2 * front, (body, rear, front)


# --- scenes ---------------------------------------------------------------------------
from parta2.data.synthetic import random_scene, simulate_frame  # noqa: E402
from parta2.data.synthetic.ground import CrossStreet  # noqa: E402
from parta2.data.synthetic.layout import PARKING_MODES, _Street  # noqa: E402


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


@pytest.fixture(scope="module")
def car_headings():
    """Labelled cars of 40 frames: (LiDAR-frame heading, heading relative to the road there)."""
    out = []
    for i in range(40):
        f = simulate_frame(3, i)
        g = f.scene.ground
        for o, box in zip(f.labelled, f.boxes):
            if o.type == "Car":
                u, _ = g.to_road(box[0], box[1])
                out.append((box[6], box[6] - float(g.road_heading(u))))
    return np.array(out)


def test_car_headings_cover_the_circle(car_headings):
    assert len(car_headings) > 300
    quadrants, _ = np.histogram(_wrap(car_headings[:, 0]), bins=4, range=(-np.pi, np.pi))
    assert quadrants.min() >= 0.1 * quadrants.sum(), quadrants
    octants, _ = np.histogram(_wrap(car_headings[:, 0]), bins=8, range=(-np.pi, np.pi))
    assert octants.min() >= 0.02 * octants.sum(), octants  # every 45 deg sector holds cars


def test_car_headings_mostly_follow_the_road_with_a_real_share_off_axis(car_headings):
    rel = np.abs(_wrap(car_headings[:, 1]))
    along = np.minimum(rel, np.pi - rel)  # 0: along the road, either way
    assert (along < np.deg2rad(10)).mean() > 0.5
    off = (along > np.deg2rad(20)).mean()
    assert 0.1 < off < 0.45, off
    # ... and seen from the ego car, fewer are axis-aligned than along their road
    ego = np.abs(_wrap(car_headings[:, 0]))
    ego_along = np.minimum(ego, np.pi - ego)
    assert (ego_along < np.deg2rad(3)).mean() < (along < np.deg2rad(3)).mean()


def test_scene_variety():
    """Curved roads, an ego car off the road's axis, side streets at angles, T-junctions,
    car parks and every parking mode all occur."""
    curved = off_axis = lots = 0
    angles, sides, modes = [], set(), set()
    for i in range(80):
        rng = np.random.default_rng(i)
        g = random_scene(rng).ground
        curved += g.road_curv != 0.0
        off_axis += abs(g.road_yaw) > 0.15
        angles += [c.angle for c in g.crosses]
        sides |= {c.side for c in g.crosses}
        st = _Street(np.random.default_rng(1000 + i), type(g)())
        lots += st.lot is not None
        modes |= {st.mode_r, st.mode_l}
    assert 20 < curved < 60 and 8 < off_axis < 40 and lots > 8
    assert sides == {0, 1, -1} and modes == set(PARKING_MODES)
    assert np.ptp(angles) > 0.6 and min(abs(np.array(angles) - np.pi / 2)) < 0.2


@pytest.mark.parametrize("curv", [0.0, 1 / 80, -1 / 300])
def test_curved_road_frame(curv):
    """to_road inverts from_road; road_heading is the direction of the u lines; v is the
    distance from the reference line."""
    g = GroundModel(road_yaw=0.4, road_curv=curv)
    u, v = np.meshgrid(np.linspace(-70, 100, 30), np.linspace(-30, 30, 7))
    x, y = g.from_road(u, v)
    u2, v2 = g.to_road(x, y)
    np.testing.assert_allclose(u2, u, atol=1e-9)
    np.testing.assert_allclose(v2, v, atol=1e-9)
    x1, y1 = g.from_road(u + 1e-5, v * 0)
    x0, y0 = g.from_road(u, v * 0)
    np.testing.assert_allclose(np.arctan2(y1 - y0, x1 - x0), _wrap(g.road_heading(u)), atol=1e-5)
    h = g.road_heading(u)
    np.testing.assert_allclose(np.hypot(x - x0, y - y0), np.abs(v), atol=1e-9)
    np.testing.assert_allclose((x - x0) * -np.sin(h) + (y - y0) * np.cos(h), v, atol=1e-9)


def test_side_street_at_an_angle_and_t_junction():
    g = GroundModel(half_road=5.0, crosses=[CrossStreet(20.0, 4.0, 1.0, 0),
                                            CrossStreet(-20.0, 4.0, 2.0, 1)])
    s = np.linspace(13.0, 30.0, 12)  # clear of the main road (|v| <= 5) by > the offsets
    for cr, sign, open_other in ((g.crosses[0], 1, True), (g.crosses[1], 1, False)):
        phi = cr.angle
        for side in (1, -1):
            x, y = cr.u + side * s * np.cos(phi), side * s * np.sin(phi)
            on = ~g.raised(x, y)
            assert on.all() if (side == sign or open_other) else not on.any()
            # beside the side street's carriageway: sidewalk
            nx, ny = -np.sin(phi) * (cr.half + 1.0), np.cos(phi) * (cr.half + 1.0)
            assert g.raised(x + nx, y + ny).all() and g.raised(x - nx, y - ny).all()


def test_frames_are_deterministic_by_seed():
    a, b, c = simulate_frame(4, 7), simulate_frame(4, 7), simulate_frame(5, 7)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


def test_dropout_grows_at_grazing_incidence():
    """Only the incidence term on: steep beams keep almost all returns, the flattest ones
    on far road lose about grazing_dropout of them, each as 1 - 0.5 (1 - cos)^4 says."""
    from parta2.data.synthetic.lidar import Lidar, LidarConfig
    from parta2.data.synthetic.primitives import PrimitiveSet

    lidar = Lidar(LidarConfig(dropout=0.0, far_dropout=0.0, grazing_dropout=0.5, max_range=200))
    scan = lidar.scan(PrimitiveSet.empty(), GroundModel(z0=-1.73), np.random.default_rng(0))
    d = lidar.ray_dir
    hits = (d[:, 2] < 0) & (1.73 / -np.minimum(d[:, 2], -1e-9) < 200)
    kept = np.zeros(len(d), bool)
    kept[scan.point_ray] = True
    cos = -d[:, 2]
    steep, flat = hits & (cos > 0.35), hits & (cos < 0.1)
    for sel in (steep, flat):
        want = 1.0 - 0.5 * ((1.0 - cos[sel]) ** 4).mean()
        assert kept[sel].mean() == pytest.approx(want, abs=0.015)
    assert kept[steep].mean() > 0.9 and kept[flat].mean() < 0.65


def test_parked_cars_in_bays_point_to_their_kerb():
    """Angled and perpendicular bays: a car driven in nose first points to the right of
    its side's traffic direction, i.e. towards the kerb (v decreases on the right side,
    increases on the left)."""
    from parta2.data.synthetic import layout

    seen = 0
    for i in range(60):
        rng = np.random.default_rng(i)
        g = layout._ground(rng)
        st = _Street(rng, g)
        if {st.mode_r, st.mode_l} == {"parallel"}:
            continue
        scene = Scene(g)
        st.lot = None
        layout._kerb_parking(rng, st, layout._Placer(scene))
        for o in scene.objects:
            u, v = g.to_road(o.box[0], o.box[1])
            rel = _wrap(o.box[6] - g.road_heading(u))
            right = v < g.v_mid
            mode = st.mode_r if right else st.mode_l
            if mode == "angled":  # never reversed in: always nose to the kerb
                toward_v = np.sin(rel)
                assert (toward_v < -0.5) if right else (toward_v > 0.5)
                seen += 1
    assert seen > 20
