"""Shared fixtures of the KITTI metric tests: builders and a slow reference.

``reference_ap`` transcribes ``shared/specs/kitti-eval.md`` §2-§4 literally:
per frame, per GT, per detection loops, overlaps from shapely polygons built
with the spec's corner formula. It is independent of parta2.eval and of
parta2.geometry, and slow (use it on small cases only).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from parta2.data.kitti import KittiObject

MIN_HEIGHT = [40, 25, 25]
MAX_OCC = [0, 1, 2]
MAX_TRUNC = [0.15, 0.30, 0.50]
NO = -1e7


def gt_obj(cls="Car", bbox=(100, 100, 200, 200), loc=(0.0, 1.5, 20.0), dims=(1.5, 1.6, 4.0),
           ry=0.0, alpha=0.0, trunc=0.0, occ=0):
    return KittiObject(cls, trunc, occ, alpha, bbox, dims, loc, ry)


def det_obj(score, cls="Car", bbox=(100, 100, 200, 200), loc=(0.1, 1.5, 20.0),
            dims=(1.5, 1.6, 4.0), ry=0.0, alpha=0.0):
    return KittiObject(cls, 0.0, 0, alpha, bbox, dims, loc, ry, score)


def d41():
    """Spec fixture D41: 41 frames, one GT and one matching detection each."""
    gts = [[gt_obj()] for _ in range(41)]
    dets = [[det_obj(1.00 - 0.01 * i)] for i in range(41)]
    return gts, dets


# --------------------------------------------------------------------------- reference


def _box_overlap(a, b, criterion):
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    if criterion == 0:
        return inter / area_a if area_a != 0 else math.nan
    union = area_a + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


def _polygon(o: KittiObject) -> Polygon:
    h, w, l = o.dimensions
    x, _, z = o.location
    c, s = math.cos(o.rotation_y), math.sin(o.rotation_y)
    pts = []
    for cx, cz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        pts.append((c * cx + s * cz + x, -s * cx + c * cz + z))
    return Polygon(pts)


def _overlap(det: KittiObject, gt: KittiObject, metric: str) -> float:
    if metric == "bbox":
        return _box_overlap(det.bbox, gt.bbox, -1)
    pd, pg = _polygon(det), _polygon(gt)
    inter = pd.intersection(pg).area
    if metric == "bev":
        union = pd.area + pg.area - inter
        return inter / union if union > 0 else 0.0
    yd, hd = det.location[1], det.dimensions[0]
    yg, hg = gt.location[1], gt.dimensions[0]
    inter *= max(0.0, min(yd, yg) - max(yd - hd, yg - hg))
    vol = lambda o: o.dimensions[0] * o.dimensions[1] * o.dimensions[2]  # noqa: E731
    return inter / (vol(det) + vol(gt) - inter)


_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}


def _clean(gts, dets, cls, diff):
    c = cls.lower()
    ig, dc = [], []
    for g in gts:
        t = g.type.lower()
        valid = 1 if t == c else (0 if _NEIGHBOUR.get(c) == t else -1)
        height = g.bbox[3] - g.bbox[1]
        ignore = g.occluded > MAX_OCC[diff] or g.truncated > MAX_TRUNC[diff] or height <= MIN_HEIGHT[diff]
        if valid == 1 and not ignore:
            ig.append(0)
        elif valid == 0 or (ignore and valid == 1):
            ig.append(1)
        else:
            ig.append(-1)
        if t == "dontcare":
            dc.append(g)
    idt = []
    for d in dets:
        if abs(d.bbox[1] - d.bbox[3]) < MIN_HEIGHT[diff]:
            idt.append(1)
        elif d.type.lower() == c:
            idt.append(0)
        else:
            idt.append(-1)
    return ig, idt, dc


def _stats(gts, dets, ov, ig, idt, dc, thr, pass2, t, metric):
    assigned = [False] * len(dets)
    tp = fp = 0
    v, delta = [], []
    for i in range(len(gts)):
        if ig[i] == -1:
            continue
        best, val, maxov, took_ign = -1, NO, 0.0, False
        for j in range(len(dets)):
            if idt[j] == -1 or assigned[j] or (pass2 and dets[j].score < t):
                continue
            o = ov[j][i]
            if not o > thr:
                continue
            if not pass2:
                if dets[j].score > val:
                    best, val = j, dets[j].score
            elif idt[j] == 0 and (o > maxov or took_ign):
                best, maxov, val, took_ign = j, o, 1, False
            elif idt[j] == 1 and val == NO:
                best, val, took_ign = j, 1, True
        if val == NO:
            pass
        elif ig[i] == 1 or idt[best] == 1:
            assigned[best] = True
        else:
            tp += 1
            v.append(dets[best].score)
            delta.append(gts[i].alpha - dets[best].alpha)
            assigned[best] = True
    sim = 0.0
    if pass2:
        fp = sum(1 for j in range(len(dets)) if not assigned[j] and idt[j] == 0 and dets[j].score >= t)
        if metric == "bbox":
            for d in dc:
                for j in range(len(dets)):
                    if (not assigned[j] and idt[j] == 0 and dets[j].score >= t
                            and _box_overlap(dets[j].bbox, d.bbox, 0) > thr):
                        assigned[j] = True
                        fp -= 1
        sim = sum((1 + math.cos(x)) / 2 for x in delta)
    return tp, fp, v, sim


def _thresholds(v, n):
    v = sorted(v, reverse=True)
    cur, out = 0.0, []
    for i, s in enumerate(v):
        l = (i + 1) / n
        r = (i + 2) / n if i < len(v) - 1 else l
        if (r - cur) < (cur - l) and i < len(v) - 1:
            continue
        out.append(s)
        cur += 1 / 40.0
    return out


_OV_CACHE: dict = {}


def _frame_overlaps(gts, dets, metric):
    key = (id(gts), id(dets), metric)
    if key not in _OV_CACHE or _OV_CACHE[key][0] is not gts:
        ov = [[_overlap(d, g, metric) if g.type.lower() != "dontcare" else 0.0 for g in gts]
              for d in dets]
        _OV_CACHE[key] = (gts, dets, ov)
    return _OV_CACHE[key][2]


def reference_curves(gt_frames, det_frames, cls, metric, diff, thr):
    """(prec (41,), aos (41,)) after the max step, by the spec's literal procedure."""
    frames = []
    n_gt = 0
    all_v = []
    for gts, dets in zip(gt_frames, det_frames):
        ig, idt, dc = _clean(gts, dets, cls, diff)
        ov = _frame_overlaps(gts, dets, metric)
        frames.append((gts, dets, ov, ig, idt, dc))
        n_gt += ig.count(0)
        all_v += _stats(gts, dets, ov, ig, idt, dc, thr, False, 0.0, metric)[2]
    T = _thresholds(all_v, n_gt) if n_gt else []
    prec, aos = np.zeros(41), np.zeros(41)
    for k, t in enumerate(T):
        tp = fp = 0
        sim = 0.0
        for gts, dets, ov, ig, idt, dc in frames:
            a, b, _, s = _stats(gts, dets, ov, ig, idt, dc, thr, True, t, metric)
            tp, fp, sim = tp + a, fp + b, sim + s
        prec[k] = tp / (tp + fp) if tp + fp else math.nan
        aos[k] = sim / (tp + fp) if tp + fp else math.nan
    for k in range(41):
        prec[k] = np.max(prec[k:])
        aos[k] = np.max(aos[k:])
    return prec, aos


def reference_ap(gt_frames, det_frames, cls, metric, diff, thr):
    """(R11, R40, AOS R11, AOS R40) in percent."""
    prec, aos = reference_curves(gt_frames, det_frames, cls, metric, diff, thr)
    r11 = lambda p: sum(p[k] for k in range(0, 41, 4)) / 11 * 100  # noqa: E731
    r40 = lambda p: sum(p[k] for k in range(1, 41)) / 40 * 100  # noqa: E731
    return r11(prec), r40(prec), r11(aos), r40(aos)


@pytest.fixture
def ref():
    """The reference implementation's functions, as a namespace."""
    import types

    return types.SimpleNamespace(ap=reference_ap, curves=reference_curves, gt=gt_obj,
                                 det=det_obj, d41=d41)
