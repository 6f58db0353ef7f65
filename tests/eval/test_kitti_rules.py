"""Each rule of the KITTI metric on hand-made cases, and random crowded scenes
checked against the literal reference procedure of conftest.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from parta2.data.kitti import KittiObject
from parta2.eval.kitti import MIN_OVERLAPS, evaluate, format_table
from parta2.eval.kitti_match import get_thresholds

TOL = 1e-4
FAR = dict(bbox=(700, 100, 800, 200), loc=(-8.0, 1.5, 20.0))  # a detection that matches nothing


def _ap(result, key, metric="bbox", kind="AP_R40", d=1):
    return result[key][kind][metric][d]


def _many(ref, n=41):
    """n frames, each one GT and one perfect detection (D41-like, scores 1 - 0.01 i)."""
    return [[ref.gt()] for _ in range(n)], [[ref.det(1.0 - 0.01 * i)] for i in range(n)]


# --------------------------------------------------------------------------- neighbour classes


def test_van_is_ignored_for_car_and_absorbs_a_car_detection(ref):
    gts, dets = _many(ref)
    # a Van GT with a Car detection on it: absorbed (neither TP nor FP), n stays 41
    gts.append([ref.gt(cls="Van")])
    dets.append([ref.det(2.0)])
    result = evaluate(gts, dets, ["Car"])
    assert _ap(result, "Car") == pytest.approx(100.0, abs=TOL)
    # without the neighbour rule the top-scored detection would be an FP
    gts[-1][0].type = "Truck"
    assert _ap(evaluate(gts, dets, ["Car"]), "Car") == pytest.approx(97.619048, abs=TOL)


def test_person_sitting_is_the_pedestrian_neighbour_but_cyclist_has_none(ref):
    gts, dets = _many(ref)
    for frame in gts:
        frame[0].type = "Pedestrian"
    for frame in dets:
        frame[0].type = "Pedestrian"
    gts.append([ref.gt(cls="Person_sitting")])
    dets.append([ref.det(2.0, cls="Pedestrian")])
    assert _ap(evaluate(gts, dets, ["Pedestrian"]), "Pedestrian") == pytest.approx(100, abs=TOL)
    for frame in gts[:-1] + dets[:-1]:
        frame[0].type = "Cyclist"
    dets[-1][0].type = "Cyclist"
    assert _ap(evaluate(gts, dets, ["Cyclist"]), "Cyclist") == pytest.approx(97.619048, abs=TOL)


def test_van_detection_for_car_is_not_an_fp_nor_a_tp(ref):
    gts, dets = _many(ref)
    dets.append([ref.det(2.0, cls="Van")])
    gts.append([])
    assert _ap(evaluate(gts, dets, ["Car"]), "Car") == pytest.approx(100.0, abs=TOL)


def test_class_names_are_case_insensitive(ref):
    gts, dets = _many(ref, 5)
    for frame in gts + dets:
        frame[0].type = "CAR"
    assert _ap(evaluate(gts, dets, ["car"]), "Car") == pytest.approx(10.0, abs=TOL)


# --------------------------------------------------------------------------- DontCare


def test_dontcare_removes_an_fp_in_2d_only(ref):
    gts, dets = _many(ref)
    gts.append([KittiObject("DontCare", -1, -1, -10, FAR["bbox"])])
    dets.append([ref.det(2.0, **FAR)])
    result = evaluate(gts, dets, ["Car"])
    assert _ap(result, "Car", "bbox") == pytest.approx(100.0, abs=TOL)
    for metric in ("bev", "3d"):
        assert _ap(result, "Car", metric) == pytest.approx(97.619048, abs=TOL)


def test_dontcare_overlap_is_relative_to_the_detection_area(ref):
    gts, dets = _many(ref)
    # the detection lies 80 % inside a much bigger DontCare box: inter/area(det) = 0.8 > 0.7
    gts.append([KittiObject("DontCare", -1, -1, -10, (600, 0, 1200, 375))])
    dets.append([ref.det(2.0, bbox=(580, 100, 680, 200), loc=FAR["loc"])])
    assert _ap(evaluate(gts, dets, ["Car"]), "Car") == pytest.approx(100.0, abs=TOL)
    dets[-1][0].bbox[:] = (560, 100, 660, 200)  # 0.6 inside: still an FP
    assert _ap(evaluate(gts, dets, ["Car"]), "Car") == pytest.approx(97.619048, abs=TOL)


def test_dontcare_detection_of_a_matched_gt_is_not_removed_twice(ref):
    gts, dets = _many(ref)
    gts[0].append(KittiObject("DontCare", -1, -1, -10, (0, 0, 1242, 375)))
    assert _ap(evaluate(gts, dets, ["Car"]), "Car") == pytest.approx(100.0, abs=TOL)


# --------------------------------------------------------------------------- difficulty filters


@pytest.mark.parametrize("occ, trunc, counted", [
    (0, 0.0, (1, 1, 1)), (1, 0.0, (0, 1, 1)), (2, 0.0, (0, 0, 1)), (3, 0.0, (0, 0, 0)),
    (0, 0.15, (1, 1, 1)), (0, 0.16, (0, 1, 1)), (0, 0.30, (0, 1, 1)), (0, 0.31, (0, 0, 1)),
    (0, 0.50, (0, 0, 1)), (0, 0.51, (0, 0, 0)),
])
def test_occlusion_and_truncation_levels(ref, occ, trunc, counted):
    gts, dets = _many(ref)
    gts.append([ref.gt(occ=occ, trunc=trunc)])  # an extra GT with no detection
    dets.append([])
    result = evaluate(gts, dets, ["Car"])
    for d in range(3):
        expected = 97.5 if counted[d] else 100.0  # n = 42 when counted
        assert _ap(result, "Car", d=d) == pytest.approx(expected, abs=TOL), d


@pytest.mark.parametrize("height, counted", [(40.0, (0, 1, 1)), (40.01, (1, 1, 1)),
                                             (25.0, (0, 0, 0)), (25.01, (0, 1, 1))])
def test_gt_height_test_is_less_or_equal(ref, height, counted):
    gts, dets = _many(ref)
    gts.append([ref.gt(bbox=(100, 100, 200, 100 + height))])
    dets.append([])
    result = evaluate(gts, dets, ["Car"])
    for d in range(3):
        expected = 97.5 if counted[d] else 100.0
        assert _ap(result, "Car", d=d) == pytest.approx(expected, abs=TOL), d


def test_detection_of_another_class_on_a_small_gt(ref):
    gts, dets = _many(ref)
    # extra Car GT of height 30 (counted from moderate) under a Pedestrian detection of 30 px:
    # easy: GT ignored; moderate: the detection is neither Car nor small (>= 25) -> an FN
    gts.append([ref.gt(bbox=(100, 100, 200, 130))])
    dets.append([ref.det(0.5, cls="Pedestrian", bbox=(100, 100, 200, 130))])
    result = evaluate(gts, dets, ["Car"])
    assert _ap(result, "Car", d=0) == pytest.approx(100.0, abs=TOL)
    assert _ap(result, "Car", d=1) == pytest.approx(97.5, abs=TOL)


def test_small_detection_of_any_class_is_never_an_fp(ref):
    gts, dets = _many(ref)
    gts.append([])
    dets.append([ref.det(2.0, cls="Pedestrian", bbox=(100, 100, 200, 120), loc=FAR["loc"])])
    result = evaluate(gts, dets, ["Car"])
    for m in ("bbox", "bev", "3d"):
        assert [_ap(result, "Car", m, d=d) for d in range(3)] == pytest.approx([100.0] * 3)


def test_small_detection_of_any_class_absorbs_a_gt_in_3d(ref):
    gts, dets = _many(ref)
    # the Pedestrian detection's 2D box is 20 px tall (ignored, idt = 1) but its 3D box is the
    # GT's: in BEV/3D pass 1 takes it (highest score), the GT is absorbed and its TP score
    # never becomes a threshold; the later Car detection (0.5) is below every threshold.
    gts.append([ref.gt()])
    dets.append([ref.det(2.0, cls="Pedestrian", bbox=(100, 100, 200, 120)), ref.det(0.5)])
    result = evaluate(gts, dets, ["Car"])
    assert _ap(result, "Car", "bbox") == pytest.approx(100.0, abs=TOL)
    for m in ("bev", "3d"):
        assert _ap(result, "Car", m) == pytest.approx(97.5, abs=TOL)


# --------------------------------------------------------------------------- scores and edge cases


def test_score_ties_pick_the_first_detection_in_file_order(ref):
    # two detections with the same score on one GT; the first (worse IoU) wins pass 1 but
    # pass 2 picks by IoU: the other is then an FP in pass 2 only.
    gts = [[ref.gt()]]
    worse = ref.det(0.5, bbox=(105, 100, 205, 200))
    better = ref.det(0.5)
    for order in ([worse, better], [better, worse]):
        r = evaluate(gts, [order], ["Car"])
        assert _ap(r, "Car", kind="AP_R11") == pytest.approx(100 / 11 * 0.5, abs=TOL)


def test_get_thresholds_with_ties():
    assert list(get_thresholds(np.array([0.5, 0.5, 0.5]), 3)) == [0.5, 0.5, 0.5]
    assert get_thresholds(np.zeros(0), 5).size == 0
    t = get_thresholds(np.linspace(1, 0, 100), 100)
    assert t.size == 41 and t[0] == 1.0


def test_no_detections_at_all(ref):
    gts, _ = _many(ref, 3)
    result = evaluate(gts, [[], [], []], ["Car", "Pedestrian"])
    for key in ("Car", "Car@relaxed", "Pedestrian", "Pedestrian@relaxed"):
        for kind in ("AP_R11", "AP_R40"):
            for m in ("bbox", "bev", "3d", "aos"):
                assert result[key][kind][m] == [0.0, 0.0, 0.0]


def test_empty_frames_and_no_frames(ref):
    gts, dets = _many(ref, 5)
    padded_g = [[]] * 3 + gts + [[]] * 3
    padded_d = [[]] * 3 + dets + [[]] * 3
    assert _ap(evaluate(padded_g, padded_d, ["Car"]), "Car") == pytest.approx(10.0, abs=TOL)
    result = evaluate([], [], ["Car"])
    assert result["Car"]["AP_R40"]["3d"] == [0.0, 0.0, 0.0]


def test_class_with_no_gt_only_fps(ref):
    gts, dets = _many(ref, 5)
    dets[0].append(ref.det(0.9, cls="Cyclist", **FAR))
    result = evaluate(gts, dets, ["Cyclist", "Car"])
    assert result["Cyclist"]["AP_R40"]["bbox"] == [0.0, 0.0, 0.0]
    assert _ap(result, "Car") == pytest.approx(10.0, abs=TOL)


def test_aos_half_when_orientation_is_flipped(ref):
    gts, dets = _many(ref)
    for frame in dets:
        frame[0].alpha = math.pi / 2  # (1 + cos(pi/2)) / 2 = 0.5
    result = evaluate(gts, dets, ["Car"])
    assert result["Car"]["AP_R40"]["aos"] == pytest.approx([50.0] * 3, abs=TOL)
    assert result["Car"]["AP_R40"]["bbox"] == pytest.approx([100.0] * 3, abs=TOL)


def test_aos_disabled_when_a_detection_has_alpha_minus_10(ref):
    gts, dets = _many(ref, 3)
    dets[1][0].alpha = -10
    result = evaluate(gts, dets, ["Car"])
    assert result["Car"]["AP_R40"]["aos"] is None
    assert "aos" not in format_table(result)


def test_result_shape_and_overlaps(ref):
    gts, dets = _many(ref, 3)
    result = evaluate(gts, dets, ["Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"])
    assert list(result)[:2] == ["Car", "Car@relaxed"] and len(result) == 12
    assert result["Truck@relaxed"]["min_overlap"] == {"bbox": 0.5, "bev": 0.5, "3d": 0.5}
    assert result["Pedestrian@relaxed"]["min_overlap"] == {"bbox": 0.5, "bev": 0.25, "3d": 0.25}
    assert set(result["Car"]["AP_R11"]) == {"bbox", "bev", "3d", "aos"}
    table = format_table(result)
    assert "Car AP@0.70, 0.70, 0.70:" in table and "Car AP_R40@0.70, 0.50, 0.50:" in table
    assert "bbox AP:" in table and "bev  AP:" in table and "3d   AP:" in table


def test_openpcdet_dict_annotations(ref):
    gts, dets = _many(ref, 5)

    def as_dict(objs, score):
        d = {"name": np.array([o.type for o in objs]),
             "truncated": np.array([o.truncated for o in objs]),
             "occluded": np.array([o.occluded for o in objs]),
             "alpha": np.array([o.alpha for o in objs]),
             "bbox": np.array([o.bbox for o in objs]).reshape(-1, 4),
             "dimensions": np.array([o.dimensions[[2, 0, 1]] for o in objs]).reshape(-1, 3),
             "location": np.array([o.location for o in objs]).reshape(-1, 3),
             "rotation_y": np.array([o.rotation_y for o in objs])}
        if score:
            d["score"] = np.array([o.score for o in objs])
        return d

    expected = evaluate(gts, dets, ["Car"])
    got = evaluate([as_dict(g, False) for g in gts], [as_dict(d, True) for d in dets], ["Car"])
    assert got == expected


def test_bad_arguments(ref):
    gts, dets = _many(ref, 2)
    with pytest.raises(ValueError, match="frames"):
        evaluate(gts, dets[:1])
    with pytest.raises(ValueError, match="unknown KITTI class"):
        evaluate(gts, dets, ["Bus"])
    dets[0][0].score = None
    with pytest.raises(ValueError, match="score"):
        evaluate(gts, dets)


# --------------------------------------------------------------------------- random scenes


def _random_scene(seed, frames=10):
    """Crowded frames: clustered GT of several classes, jittered duplicates, tied scores."""
    rng = np.random.default_rng(seed)
    types = ["Car", "Car", "Pedestrian", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"]
    gts, dets = [], []
    for _ in range(frames):
        g, d = [], []
        for _ in range(rng.integers(0, 9)):
            cls = types[rng.integers(len(types))]
            x, z = rng.uniform(-1.5, 1.5), rng.uniform(10, 12)
            dims = (1.5, 1.6, 4.0) if cls in ("Car", "Van", "Truck") else (1.7, 0.7, 0.9)
            u, v = rng.uniform(100, 130), rng.uniform(100, 110)
            box = (u, v, u + rng.uniform(40, 60), v + rng.choice([24, 30, 45, 60, 80]))
            ry = rng.uniform(-np.pi, np.pi)
            g.append(KittiObject(cls, rng.choice([0, 0, 0.2, 0.4, 0.6]), rng.choice([0, 0, 1, 2, 3]),
                                 rng.uniform(-3, 3), box, dims, (x, 1.6, z), ry))
            for _ in range(rng.choice([0, 1, 1, 1, 2, 3])):
                jit = rng.normal(0, 0.15, 2)
                dbox = np.array(box) + rng.normal(0, 2.0, 4)
                dcls = cls if rng.random() < 0.8 else types[rng.integers(len(types))]
                d.append(KittiObject(dcls, 0, 0, rng.uniform(-3, 3), dbox,
                                     np.array(dims) * rng.uniform(0.9, 1.1, 3),
                                     (x + jit[0], 1.6 + rng.normal(0, 0.1), z + jit[1]),
                                     ry + rng.normal(0, 0.2), float(rng.integers(1, 9)) / 8))
        if rng.random() < 0.5:
            g.append(KittiObject("DontCare", -1, -1, -10, (150, 90, 260, 200)))
        for _ in range(rng.integers(0, 4)):
            u = rng.uniform(0, 300)
            d.append(KittiObject(types[rng.integers(5)], 0, 0, 0.0, (u, 100, u + 40, 100 + 50),
                                 (1.5, 1.6, 4.0), (rng.uniform(-3, 3), 1.6, rng.uniform(9, 13)),
                                 0.0, float(rng.integers(1, 9)) / 8))
        rng.shuffle(d)
        gts.append(g)
        dets.append(d)
    return gts, dets


@pytest.mark.parametrize("seed, frames", [(0, 10), (1, 10), (2, 10), (3, 10), (4, 60)])
def test_random_crowded_scenes_match_the_reference(ref, seed, frames):
    gts, dets = _random_scene(seed, frames)
    classes = ["Car", "Pedestrian", "Cyclist"]
    result = evaluate(gts, dets, classes)
    for cls in classes:
        ci = ["Car", "Pedestrian", "Cyclist"].index(cls)
        for s in ("strict", "relaxed"):
            key = cls if s == "strict" else f"{cls}@relaxed"
            for m in ("bbox", "bev", "3d"):
                thr = MIN_OVERLAPS[s][m][ci]
                for d in range(3):
                    r11, r40, a11, a40 = ref.ap(gts, dets, cls, m, d, thr)
                    got = result[key]
                    assert got["AP_R11"][m][d] == pytest.approx(r11, abs=1e-9), (key, m, d)
                    assert got["AP_R40"][m][d] == pytest.approx(r40, abs=1e-9), (key, m, d)
                    if m == "bbox":
                        assert got["AP_R11"]["aos"][d] == pytest.approx(a11, abs=1e-9)
                        assert got["AP_R40"]["aos"][d] == pytest.approx(a40, abs=1e-9)


def test_sequential_path_alone_matches_the_reference(ref, monkeypatch):
    """Force every GT through the sequential (conflict) path; results must not change."""
    import parta2.eval.kitti_match as km

    original = km._picks
    monkeypatch.setattr(km, "_picks", lambda seg, det, frame, k0, conflict, n, w: original(
        seg, det, frame, k0, np.ones_like(conflict), n, w))
    gts, dets = _random_scene(7, 12)
    result = evaluate(gts, dets, ["Car", "Pedestrian"])
    for ci, cls in enumerate(["Car", "Pedestrian"]):
        for m in ("bbox", "bev", "3d"):
            thr = MIN_OVERLAPS["relaxed"][m][ci]
            for d in range(3):
                r11, r40, _, _ = ref.ap(gts, dets, cls, m, d, thr)
                assert result[f"{cls}@relaxed"]["AP_R11"][m][d] == pytest.approx(r11, abs=1e-9)
                assert result[f"{cls}@relaxed"]["AP_R40"][m][d] == pytest.approx(r40, abs=1e-9)


def test_regression_every_gt_shares_its_detection(ref):
    """Regression: a case with only conflicting GTs (no simple ones) used to crash."""
    gts = [[ref.gt(), ref.gt(bbox=(105, 100, 205, 200))]]
    dets = [[ref.det(0.9, bbox=(102, 100, 202, 200))]]
    result = evaluate(gts, dets, ["Car"])
    assert result["Car"]["AP_R11"]["bbox"] == pytest.approx([100 / 11] * 3, abs=TOL)
    assert result["Car"]["AP_R40"]["bbox"] == [0.0, 0.0, 0.0]


def test_regression_ground_truth_as_detections_gives_100(ref):
    """Spec §6.6 ([RI] bug): identical rotated boxes must have IoU 1, so GT used as
    detections scores 100 in every metric (>= 41 GT per class: no R40 cap)."""
    rng = np.random.default_rng(5)
    gts, dets = [], []
    for _ in range(45):
        frame = []
        for k, (cls, dims) in enumerate([("Car", (1.5, 1.6, 3.9)), ("Pedestrian", (1.7, 0.6, 0.8)),
                                         ("Cyclist", (1.7, 0.6, 1.8))]):
            x = -8.0 + 8.0 * k + rng.uniform(-1, 1)
            frame.append(ref.gt(cls=cls, bbox=(300 * k + 10, 100, 300 * k + 110, 200),
                                loc=(x, 1.6, 15 + rng.uniform(0, 30)), dims=dims,
                                ry=rng.uniform(-np.pi, np.pi), alpha=rng.uniform(-3, 3)))
        gts.append(frame)
        dets.append([KittiObject(o.type, 0, 0, o.alpha, o.bbox, o.dimensions, o.location,
                                 o.rotation_y, score=float(rng.random())) for o in frame])
    result = evaluate(gts, dets, "Car Pedestrian Cyclist".split())
    for key, entry in result.items():
        for kind in ("AP_R11", "AP_R40"):
            for m in ("bbox", "bev", "3d", "aos"):
                assert entry[kind][m] == pytest.approx([100.0] * 3, abs=TOL), (key, kind, m)
    assert evaluate(gts, dets, "Car")["Car"]["AP_R40"]["3d"] == pytest.approx([100.0] * 3)
