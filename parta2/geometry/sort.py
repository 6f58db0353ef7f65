"""A stable argsort that every graph runtime computes exactly.

``torch.sort(stable=True)`` has no ONNX form: ONNX sorts with ``TopK``, whose spec orders
ties by index, but OpenVINO's ``TopK`` does not (measured: 200 000 keys with ties), and
torch's ``topk`` promises no tie order at all. The usual way round it, sorting
``key * N + index``, needs integers beyond 2**31: OpenVINO's CPU plugin computes int64 in
int32 (openvinotoolkit/openvino #24072, #35823), so those keys wrap and the order is garbage. :func:`stable_argsort` therefore sorts least significant bit first,
one stable binary partition (a bitwise and, two cumulative sums, a scatter) per bit of the
largest key: no product of keys, no integer division (OpenVINO divides integers above
2**24 through float32).
"""

from __future__ import annotations

import torch
from torch import Tensor

from parta2.capture import capturing

__all__ = ["lexsort", "stable_argsort"]

#: bits of a key when no bound is given: keys below 2**31, OpenVINO's integer range
MAX_KEY_BITS = 31


def stable_argsort(keys: Tensor, max_key: int | None = None) -> Tensor:
    """``torch.sort(keys, stable=True).indices`` of (N,) non-negative integer ``keys``.

    Eagerly it is that call. While a graph is captured it is a radix sort of
    ``max_key.bit_length()`` rounds (31 without ``max_key``), each a stable partition of
    the current order by one bit: the same permutation, from ops whose integers stay
    below N (and the keys themselves)."""
    if not capturing():
        return torch.sort(keys, stable=True).indices
    bits = max(int(max_key).bit_length(), 1) if max_key is not None else MAX_KEY_BITS
    perm = torch.arange(keys.shape[0], device=keys.device)
    cur = keys.long()  # the keys in the current order
    for b in range(bits):
        # a bitwise and, not % 2: OpenVINO divides integers above 2**24 inexactly (float)
        one = (torch.bitwise_and(cur, 1 << b) != 0).long()
        zero = 1 - one
        pos = torch.where(one.bool(), zero.sum() + torch.cumsum(one, 0) - 1, torch.cumsum(zero, 0) - 1)
        perm = torch.empty_like(perm).scatter_(0, pos, perm)
        cur = torch.empty_like(cur).scatter_(0, pos, cur)
    return perm


def lexsort(major: Tensor, minor: Tensor, max_major: int | None = None,
            max_minor: int | None = None) -> Tensor:
    """The order of (N,) non-negative integer pairs by ``major``, then ``minor``, then index.

    Eagerly one sort of ``major * (max(minor) + 1) + minor`` (int64); while a graph is
    captured two :func:`stable_argsort` passes, ``minor`` first (least significant first)."""
    if not capturing():
        span = int(minor.max()) + 1 if minor.numel() else 1
        return torch.sort(major.long() * span + minor.long(), stable=True).indices
    by_minor = stable_argsort(minor, max_minor)
    return by_minor[stable_argsort(major[by_minor], max_major)]
