"""Rotated bird's-eye-view non-maximum suppression (DESIGN.md §2 box convention).

Shape shorthand: N boxes, K candidates after ``pre_max``, P candidate pairs.

Greedy NMS: walk the boxes by descending score, keep a box unless a kept box
overlaps it with BEV IoU ``> iou_threshold``. Implemented blockwise so that no
(K, K) IoU matrix is ever built and no pair is clipped needlessly:

1. candidates (the top ``pre_max`` by score, stable order for ties) are cut
   into blocks of ``_BLOCK`` in score order;
2. each block is first tested against the boxes kept so far (only pairs whose
   bounding circles meet, and only those whose IoU upper bound exceeds the
   threshold are clipped exactly);
3. the survivors of the block suppress each other by the same sparse test,
   resolved by a cheap greedy pass over their (few) overlapping pairs on the
   CPU;
4. it stops as soon as ``post_max`` boxes are kept.

The result equals the textbook greedy loop over a full IoU matrix
(``tests/geometry/test_nms.py`` checks it against one).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from parta2.capture import capturing
from parta2.geometry.boxes import check_boxes
from parta2.geometry.iou import candidate_pairs, pair_iou_bev_exceeds
from parta2.geometry.sort import stable_argsort

__all__ = ["nms_bev", "nms_bev_multiclass", "nms_bev_graph", "stable_descending_order"]

# Candidates processed per block (score order). Larger blocks mean fewer Python
# iterations, smaller ones earlier stops at post_max; 512 is a fair middle.
_BLOCK = 512


def _check_scores(scores: Tensor, n: int, fn: str, name: str = "scores") -> None:
    if not isinstance(scores, Tensor) or scores.shape != (n,):
        got = tuple(scores.shape) if isinstance(scores, Tensor) else type(scores).__name__
        raise ValueError(f"{fn}: argument '{name}' must be (N,) = ({n},), got {got}")
    if scores.is_floating_point() and n and not bool(torch.isfinite(scores).all()):
        raise ValueError(f"{fn}: argument '{name}' contains non-finite values (nan/inf)")


def _check_limit(value: int | None, fn: str, name: str) -> None:
    if value is not None and (not isinstance(value, (int, np.integer)) or value < 0):
        raise ValueError(f"{fn}: argument '{name}' must be None or an int >= 0, got {value!r}")


def _greedy(num: int, ia: np.ndarray, ib: np.ndarray, limit: int) -> np.ndarray:
    """Greedy pass over sparse suppression pairs (ia < ib, grouped by ia); kept positions."""
    ptr = np.searchsorted(ia, np.arange(num + 1))
    removed = np.zeros(num, dtype=bool)
    keep = []
    for i in range(num):
        if removed[i]:
            continue
        keep.append(i)
        if len(keep) >= limit:
            break
        s, e = ptr[i], ptr[i + 1]
        if e > s:
            removed[ib[s:e]] = True
    return np.asarray(keep, dtype=np.int64)


def _nms_sorted(boxes: Tensor, thr: Tensor, post_max: int) -> Tensor:
    """Greedy NMS of boxes already sorted by descending score.

    Args:
        boxes: (K, 7) float64. thr: (K,) float64 per-box IoU threshold (the
            threshold of the box being suppressed). post_max: keep at most this many.

    Returns:
        (k,) int64 positions into ``boxes`` (ascending = descending score).
    """
    dev = boxes.device
    kept: list[Tensor] = []
    kept_boxes = boxes[:0]
    n_kept = 0
    for start in range(0, boxes.shape[0], _BLOCK):
        if n_kept >= post_max:
            break
        blk, tb = boxes[start : start + _BLOCK], thr[start : start + _BLOCK]
        alive = torch.ones(blk.shape[0], dtype=torch.bool, device=dev)
        if n_kept:
            ia, ib = candidate_pairs(kept_boxes, blk)
            if ia.numel():
                hit = pair_iou_bev_exceeds(kept_boxes[ia], blk[ib], tb[ib])
                alive[ib[hit]] = False
        surv = alive.nonzero(as_tuple=True)[0]
        if surv.numel() == 0:
            continue
        sub, ts = blk[surv], tb[surv]
        ia, ib = candidate_pairs(sub, sub)
        upper = ia < ib
        ia, ib = ia[upper], ib[upper]
        if ia.numel():
            hit = pair_iou_bev_exceeds(sub[ia], sub[ib], ts[ib])
            ia, ib = ia[hit], ib[hit]
        local = _greedy(surv.numel(), ia.cpu().numpy(), ib.cpu().numpy(), post_max - n_kept)
        new = surv[torch.from_numpy(local).to(dev)]
        kept.append(new + start)
        kept_boxes = torch.cat([kept_boxes, blk[new]])
        n_kept += new.numel()
    if not kept:
        return torch.zeros(0, dtype=torch.int64, device=dev)
    return torch.cat(kept)


def _nms(boxes64: Tensor, scores: Tensor, thr: Tensor, pre_max: int | None, post_max: int | None):
    order = torch.sort(scores, descending=True, stable=True).indices
    if pre_max is not None:
        order = order[:pre_max]
    limit = order.numel() if post_max is None else min(post_max, order.numel())
    if limit == 0:
        return torch.zeros(0, dtype=torch.int64, device=scores.device)
    pos = _nms_sorted(boxes64[order], thr[order], limit)
    return order[pos]


def nms_bev(
    boxes: Tensor,
    scores: Tensor,
    iou_threshold: float,
    pre_max: int | None = None,
    post_max: int | None = None,
) -> Tensor:
    """Rotated BEV NMS.

    Args:
        boxes: (N, 7) LiDAR boxes (z and dz are ignored).
        scores: (N,) box scores.
        iou_threshold: a box is suppressed by a kept, higher-scored box when
            their BEV IoU is ``> iou_threshold``.
        pre_max: consider only the ``pre_max`` highest-scored boxes (None: all).
        post_max: keep at most this many (None: no limit).

    Returns:
        (K,) int64 indices into ``boxes`` by descending score (ties: lower index
        first), on the boxes' device.
    """
    fn = "nms_bev"
    check_boxes(boxes, fn, "boxes")
    _check_scores(scores, boxes.shape[0], fn)
    _check_limit(pre_max, fn, "pre_max")
    _check_limit(post_max, fn, "post_max")
    if scores.device != boxes.device:
        raise ValueError(f"{fn}: arguments 'boxes' and 'scores' must be on one device")
    thr = torch.full((boxes.shape[0],), float(iou_threshold), dtype=torch.float64, device=boxes.device)
    return _nms(boxes.detach().double(), scores.detach(), thr, pre_max, post_max)


def nms_bev_multiclass(
    boxes: Tensor,
    scores: Tensor,
    labels: Tensor,
    iou_threshold: float | Tensor,
    pre_max: int | None = None,
    post_max: int | None = None,
) -> Tensor:
    """Class-aware rotated BEV NMS: boxes of different labels never suppress each other.

    One NMS pass with the offset trick: each label's boxes are moved along x
    by ``label * span`` (float64, beyond the extent of all boxes), so classes
    cannot overlap. ``pre_max`` / ``post_max`` count boxes of all classes
    together (the top ``pre_max`` scores overall; at most ``post_max`` kept).

    Args:
        boxes: (N, 7) LiDAR boxes.
        scores: (N,) scores.
        labels: (N,) integer class labels (any values, e.g. 1..K).
        iou_threshold: a float for every class, or a (N,) tensor holding each
            box's own class threshold (e.g. ``thr_per_class[labels]``).
        pre_max, post_max: as in :func:`nms_bev`.

    Returns:
        (K,) int64 indices into ``boxes`` by descending score.
    """
    fn = "nms_bev_multiclass"
    check_boxes(boxes, fn, "boxes")
    n = boxes.shape[0]
    _check_scores(scores, n, fn)
    _check_scores(labels, n, fn, "labels")
    if labels.is_floating_point():
        raise ValueError(f"{fn}: argument 'labels' must be an integer tensor, got {labels.dtype}")
    _check_limit(pre_max, fn, "pre_max")
    _check_limit(post_max, fn, "post_max")
    if scores.device != boxes.device or labels.device != boxes.device:
        raise ValueError(f"{fn}: arguments 'boxes', 'scores' and 'labels' must be on one device")
    if isinstance(iou_threshold, Tensor):
        _check_scores(iou_threshold, n, fn, "iou_threshold")
        thr = iou_threshold.to(device=boxes.device, dtype=torch.float64)
    else:
        thr = torch.full((n,), float(iou_threshold), dtype=torch.float64, device=boxes.device)
    b64 = boxes.detach().double()
    if n:
        extent = b64[:, 0:2].abs().max() + torch.hypot(b64[:, 3], b64[:, 4]).max()
        span = 2 * extent + 10.0
        _, dense_labels = torch.unique(labels, return_inverse=True)
        b64 = b64.clone()
        b64[:, 0] = b64[:, 0] + dense_labels.to(torch.float64) * span
    return _nms(b64, scores.detach(), thr, pre_max, post_max)


def stable_descending_order(scores: Tensor) -> Tensor:
    """``torch.sort(scores, descending=True, stable=True).indices`` from exportable ops.

    Ties matter: boxes of empty space get identical scores. A first sort gives each score
    its rank among the distinct values (descending); :func:`~parta2.geometry.sort.stable_argsort`
    of the ranks then breaks ties by index whatever the first sort's own tie rule."""
    values, perm = torch.sort(scores, descending=True)
    new_value = torch.cat([torch.ones_like(values[:1], dtype=torch.bool),
                           values[1:] != values[:-1]])
    rank = torch.zeros_like(perm).scatter_(0, perm, torch.cumsum(new_value.long(), 0) - 1)
    n = scores.shape[0]
    return stable_argsort(rank, n - 1 if isinstance(n, int) else None)  # a static count: fewer rounds


def nms_bev_graph(boxes: Tensor, scores: Tensor, iou_threshold: float, post_max: int,
                  labels: Tensor | None = None, pre_max: int | None = None) -> Tensor:
    """Greedy rotated BEV NMS in a form ``torch.export`` and ONNX capture: the same kept
    boxes as :func:`nms_bev` (``labels`` given: :func:`nms_bev_multiclass`), no validation.

    One ``while_loop`` (an ONNX ``Loop``) of rounds, at most ``post_max``, each: pick the
    highest-scored live box, test it against the live boxes whose bounding circles meet
    its own (exact IoU on those pairs only, by the same clipping as :func:`nms_bev`),
    remove it and the boxes it suppresses; stop when none is live. A sentinel slot past
    the last box keeps every tensor non-empty.

    Args:
        boxes: (N, 7); scores: (N,); labels: optional (N,) integer classes.
        iou_threshold: suppress at BEV IoU ``> iou_threshold``.
        post_max: keep at most this many.
        pre_max: consider only the ``pre_max`` best scores.
    Returns:
        (K <= post_max,) int64 indices into ``boxes`` by descending score.
    """
    from torch._higher_order_ops.while_loop import while_loop

    def norm(x: Tensor, y: Tensor) -> Tensor:  # hypot, in ops ONNX has
        return torch.sqrt(x * x + y * y)

    if capturing():
        order = stable_descending_order(scores.detach())
    else:
        order = torch.sort(scores.detach(), descending=True, stable=True).indices
    if pre_max is not None:
        order = order[:pre_max]
    b = boxes.detach().double().index_select(0, order)  # (K, 7)
    sentinel = b.new_tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    b = torch.cat([b, sentinel])  # (K + 1, 7)
    if labels is not None:  # classes apart along x (nms_bev_multiclass's offset trick)
        span = 2 * (b[:, 0:2].abs().amax(dim=(0, 1)) + norm(b[:, 3], b[:, 4]).amax(dim=0)) + 10.0
        lab = torch.cat([labels.index_select(0, order).double(), b.new_zeros(1)])
        b = torch.cat([b[:, :1] + lab[:, None] * span, b[:, 1:]], dim=1)
    k = order.shape[0]
    slot = torch.arange(b.shape[0], device=b.device)
    real = slot < k
    radius = 0.5 * norm(b[:, 3], b[:, 4]) * (1 + 1e-6) + 1e-6  # slack as candidate_pairs'
    thr = float(iou_threshold)
    post_max = int(post_max)
    rounds = torch.arange(post_max, device=b.device)

    def live(alive, picks, n):
        return (n < post_max) & (alive & real).any()

    def step(alive, picks, n):
        i = torch.argmax((alive & real).to(torch.int32))  # first live box (0-dim)
        bi = b.index_select(0, i.view(1))  # (1, 7)
        ri = radius.index_select(0, i.view(1))
        near = alive & real & (slot != i) & (
            norm(b[:, 0] - bi[:, 0], b[:, 1] - bi[:, 1]) <= radius + ri)
        cand = near.nonzero().squeeze(1)
        hit = pair_iou_bev_exceeds(bi.expand(cand.shape[0], 7), b.index_select(0, cand), thr)
        suppressed = torch.zeros_like(alive).index_put((cand,), hit)
        return (alive & ~suppressed & (slot != i), torch.where(rounds == n, i, picks), n + 1)

    alive = torch.ones(b.shape[0], dtype=torch.bool, device=b.device)
    picks = torch.zeros(post_max, dtype=torch.int64, device=b.device)
    n = torch.zeros((), dtype=torch.int64, device=b.device)
    if post_max > 0 and capturing():
        alive, picks, n = while_loop(live, step, (alive, picks, n))
    else:  # eagerly: the same rounds as a Python loop (while_loop would compile its body)
        while post_max > 0 and bool(live(alive, picks, n)):
            alive, picks, n = step(alive, picks, n)
    return order.index_select(0, picks[rounds < n])
