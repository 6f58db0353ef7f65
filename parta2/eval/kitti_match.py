"""The matching core of the KITTI metric, vectorised over frames and thresholds.

Implements ``shared/specs/kitti-eval.md`` §2-§3 (``computeStatistics``,
``getThresholds``, ``eval_class`` of the devkit [DK]) for one metric, class,
difficulty and overlap threshold, given the overlaps of same-frame
(GT, detection) pairs.

How the sequential greedy matching is made fast without changing its result:

- Only *candidate* pairs matter: ``ignored_gt != -1``, ``ignored_det != -1`` and
  overlap > threshold. They are few (a GT overlaps 1-3 detections).
- A GT none of whose candidate detections is a candidate of another GT is
  *simple*: what it picks cannot be taken from it or by it from anyone else, so
  every simple GT picks "the first available detection in priority order"
  independently. Pass 1's priority is (score desc, file order); pass 2's is
  (valid detections by IoU desc, file order; then ignored ones in file order),
  which reproduces the devkit's ``if`` chain. A detection of score s is
  available at every threshold index k >= k0 (thresholds descend), so a pair's
  pick interval over k is [k0, min k0 of the higher-priority pairs): all 41
  thresholds at once, no loop.
- The other GTs (sharing a detection, e.g. crowded pedestrians) run the exact
  sequential procedure, GT after GT in file order per frame, vectorised across
  frames (one step per GT rank) and across the 41 thresholds.

Shape shorthand: G GTs and D detections of all frames, P candidate pairs,
K threshold rows (<= 41).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "NO_DETECTION",
    "N_SAMPLE_PTS",
    "MIN_HEIGHT",
    "MAX_OCCLUSION",
    "MAX_TRUNCATION",
    "get_thresholds",
    "precision_curve",
    "ap_r11",
    "ap_r40",
    "max_to_the_right",
]

NO_DETECTION = -1e7  # [DK] NO_DETECTION: pass 1's initial "best score"
N_SAMPLE_PTS = 41  # [DK] N_SAMPLE_PTS: recall sample points / max thresholds
MIN_HEIGHT = (40.0, 25.0, 25.0)  # px, easy / moderate / hard ([DK] l.53)
MAX_OCCLUSION = (0, 1, 2)  # [DK] l.54
MAX_TRUNCATION = (0.15, 0.30, 0.50)  # [DK] l.55


def get_thresholds(scores: np.ndarray, num_gt: int) -> np.ndarray:
    """[DK] ``getThresholds``: <= 41 scores where recall is closest to k/40.

    ``scores``: pass-1 TP scores of all frames (any order). Kept as the
    devkit's sequential double-precision loop: ties decide the outcome.
    """
    v = sorted((float(s) for s in scores), reverse=True)
    cur = 0.0
    out = []
    last = len(v) - 1
    step = 1.0 / (N_SAMPLE_PTS - 1.0)
    for i, s in enumerate(v):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < last else l_recall
        if (r_recall - cur) < (cur - l_recall) and i < last:
            continue
        out.append(s)
        cur += step
    return np.array(out, dtype=np.float64)


def ap_r11(prec: np.ndarray) -> float:
    """11-point AP in percent: ``100/11 · Σ_{k=0,4,..,40} prec[k]``."""
    total = 0.0
    for k in range(0, N_SAMPLE_PTS, 4):
        total += float(prec[k])
    return total / 11 * 100


def ap_r40(prec: np.ndarray) -> float:
    """40-point AP in percent: ``100/40 · Σ_{k=1..40} prec[k]`` (official since 2019)."""
    total = 0.0
    for k in range(1, N_SAMPLE_PTS):
        total += float(prec[k])
    return total / 40 * 100


# --------------------------------------------------------------------------- pick helpers


def _first_available_intervals(seg: np.ndarray, k0: np.ndarray, n_rows: int):
    """Row interval in which each pair is its segment's first available pair.

    Args:
        seg: (P,) non-decreasing int64 segment (GT) ids; within a segment pairs
            are in priority order.
        k0: (P,) int64 first row at which the pair is available (available at
            every row >= k0; ``n_rows`` = never).
        n_rows: number of rows K.

    Returns:
        ``(start, end)`` (P,) each: the pair is the pick at rows ``start <= k < end``
        (an empty interval if ``start >= end``).
    """
    if seg.size == 0:
        return k0, k0
    offset = n_rows + 1
    key = k0 - seg * offset  # earlier segments never lower the running minimum
    incl = np.minimum.accumulate(key) + seg * offset  # min k0 over the segment so far
    end = np.empty_like(k0)
    end[0] = n_rows
    end[1:] = incl[:-1]
    end[np.flatnonzero(seg[1:] != seg[:-1]) + 1] = n_rows
    return k0, np.minimum(end, n_rows)


def _interval_sum(start, end, weights, n_rows: int) -> np.ndarray:
    """Σ weights over the pairs whose [start, end) interval contains row k, (K,)."""
    keep = start < end
    s, e, w = start[keep], end[keep], weights[keep]
    acc = np.bincount(s, weights=w, minlength=n_rows + 1) - np.bincount(
        e, weights=w, minlength=n_rows + 1)
    return np.cumsum(acc, dtype=np.float64)[:n_rows]


def _sequential_picks(seg, det, frame, k0, n_rows: int) -> np.ndarray:
    """Exact sequential greedy matching for GTs that share detections.

    Args:
        seg: (P,) GT index per pair, non-decreasing (GT index order = frame,
            then file order); pairs of a GT in priority order.
        det: (P,) detection index per pair.
        frame: (P,) frame index per pair.
        k0: (P,) first available row per pair.
        n_rows: K.

    Returns:
        (K, P) bool, ``True`` where the pair is the GT's pick at row k.
    """
    P = seg.size
    picks = np.zeros((n_rows, P), dtype=bool)
    if P == 0:
        return picks
    new_gt = np.r_[True, seg[1:] != seg[:-1]]
    gt_frame = frame[new_gt]
    g = np.arange(gt_frame.size)
    first_in_frame = np.r_[True, gt_frame[1:] != gt_frame[:-1]]
    gt_rank = g - np.maximum.accumulate(np.where(first_in_frame, g, 0))
    pair_rank = gt_rank[np.cumsum(new_gt) - 1]
    _, det_loc = np.unique(det, return_inverse=True)
    assigned = np.zeros((n_rows, det_loc.max() + 1), dtype=bool)
    rows = np.arange(n_rows)[:, None]
    for r in range(int(gt_rank.max()) + 1):  # one step per GT rank; frames in parallel
        sel = np.flatnonzero(pair_rank == r)
        dl = det_loc[sel]
        avail = (rows >= k0[sel][None, :]) & ~assigned[:, dl]  # (K, Pr)
        csum = np.cumsum(avail, axis=1)
        starts = np.flatnonzero(np.r_[True, seg[sel][1:] != seg[sel][:-1]])
        before = np.zeros((n_rows, starts.size), dtype=csum.dtype)
        before[:, 1:] = csum[:, starts[1:] - 1]
        seg_of = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, sel.size]))
        first = avail & (csum - before[:, seg_of] == 1)
        picks[:, sel] = first
        kk, pp = np.nonzero(first)
        assigned[kk, dl[pp]] = True
    return picks


def _picks(seg, det, frame, k0, conflict, n_rows: int, weights: list[np.ndarray]):
    """Per-row sums of ``weights`` over the picked pairs, simple and conflicting GTs.

    Returns a list of (K,) arrays, one per weight vector.
    """
    simple = ~conflict
    start, end = _first_available_intervals(seg[simple], k0[simple], n_rows)
    out = [_interval_sum(start, end, w[simple], n_rows) for w in weights]
    if conflict.any():
        pk = _sequential_picks(seg[conflict], det[conflict], frame[conflict], k0[conflict], n_rows)
        for o, w in zip(out, weights):
            o += pk.astype(np.float64) @ w[conflict]
    return out


# --------------------------------------------------------------------------- one evaluation


def precision_curve(
    pair_gt: np.ndarray,
    pair_det: np.ndarray,
    pair_ov: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_det: np.ndarray,
    det_score: np.ndarray,
    det_frame: np.ndarray,
    det_in_dontcare: np.ndarray,
    delta_alpha: np.ndarray | None,
    min_overlap: float,
):
    """Precision (and AOS) curves over the 41 threshold indices, before the max step.

    Args:
        pair_gt, pair_det: (P,) int64 same-frame (GT, detection) pairs sorted by
            GT then detection index (global indices: frame, then file order).
        pair_ov: (P,) float64 overlap of each pair (this metric).
        ignored_gt: (G,) int8 -1/0/1 (spec §2) for this class and difficulty.
        ignored_det: (D,) int8 -1/0/1.
        det_score: (D,) float64.
        det_frame: (D,) int64 frame of each detection.
        det_in_dontcare: (D,) bool, criterion-0 overlap with a DontCare box of the
            frame > min_overlap (all False for BEV/3D).
        delta_alpha: (P,) ``alpha_gt - alpha_det`` per pair, or None (no AOS).
        min_overlap: the threshold (strict ``>``).

    Returns:
        ``(prec, aos, num_gt)``: (41,) float64 each (aos None without
        ``delta_alpha``), zeros past the thresholds, NaN where TP+FP = 0.
    """
    num_gt = int((ignored_gt == 0).sum())
    keep = (pair_ov > min_overlap) & (ignored_gt[pair_gt] != -1) & (ignored_det[pair_det] != -1)
    pg, pd, ov = pair_gt[keep], pair_det[keep], pair_ov[keep]
    score = det_score[pd]
    ig_p, idt_p = ignored_gt[pg], ignored_det[pd]
    frame = det_frame[pd]
    shared = np.bincount(pd, minlength=det_score.size)[pd] > 1
    conflict = np.bincount(pg, weights=shared, minlength=ignored_gt.size)[pg] > 0
    is_tp = ((ig_p == 0) & (idt_p == 0)).astype(np.float64)

    # Pass 1: best score (first in file order among ties); scores <= NO_DETECTION never match.
    order = np.lexsort((pd, -score, pg))
    k0 = (score[order] <= NO_DETECTION).astype(np.int64)
    simple = ~conflict[order]
    start, end = _first_available_intervals(pg[order][simple], k0[simple], 1)
    tp_scores = [score[order][simple][(start < end) & (is_tp[order][simple] > 0)]]
    if conflict.any():
        c = ~simple
        pk = _sequential_picks(pg[order][c], pd[order][c], frame[order][c], k0[c], 1)[0]
        tp_scores.append(score[order][c][pk & (is_tp[order][c] > 0)])
    thresholds = get_thresholds(np.concatenate(tp_scores), num_gt) if num_gt else np.zeros(0)
    n_rows = thresholds.size
    prec = np.zeros(N_SAMPLE_PTS)
    aos = None if delta_alpha is None else np.zeros(N_SAMPLE_PTS)
    if n_rows == 0:
        return prec, aos, num_gt

    # Pass 2 at every threshold: best IoU among valid dets, else the first ignored det.
    invalid = (idt_p != 0).astype(np.int64)
    order = np.lexsort((pd, np.where(invalid == 1, 0.0, -ov), invalid, pg))
    # available at row k iff score >= thresholds[k] (descending) iff k >= #{thresholds > score}
    k0 = np.searchsorted(-thresholds, -score[order], side="left").astype(np.int64)
    valid_nodc = ((idt_p == 0) & ~det_in_dontcare[pd]).astype(np.float64)[order]
    weights = [is_tp[order], valid_nodc]
    if delta_alpha is not None:
        weights.append(is_tp[order] * (1.0 + np.cos(delta_alpha[keep][order])) / 2.0)
    sums = _picks(pg[order], pd[order], frame[order], k0, conflict[order], n_rows, weights)
    tp, picked_valid_nodc = sums[0], sums[1]
    # FP: valid detections above the threshold, neither assigned nor inside a DontCare box.
    fp_scores = np.sort(det_score[(ignored_det == 0) & ~det_in_dontcare])
    n_valid = fp_scores.size - np.searchsorted(fp_scores, thresholds, side="left")
    fp = n_valid - picked_valid_nodc
    with np.errstate(invalid="ignore", divide="ignore"):
        prec[:n_rows] = tp / (tp + fp)
        if aos is not None:
            aos[:n_rows] = sums[2] / (tp + fp)
    return prec, aos, num_gt


def max_to_the_right(curve: np.ndarray) -> np.ndarray:
    """``curve[k] = max(curve[k:])`` (NaN propagates, as numpy's max in [PY])."""
    return np.maximum.accumulate(curve[::-1])[::-1]
