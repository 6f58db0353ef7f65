"""stable_argsort / lexsort: the graph form (radix passes) equals torch's stable sort."""

from __future__ import annotations

from unittest import mock

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from parta2.geometry import sort as S


def _captured(fn, *args, **kw):
    with mock.patch.object(S, "capturing", return_value=True):
        return fn(*args, **kw)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 2**31 - 1) | st.integers(0, 5), max_size=300))
def test_radix_form_equals_stable_sort(values):
    keys = torch.tensor(values, dtype=torch.int64)
    want = torch.sort(keys, stable=True).indices
    assert torch.equal(S.stable_argsort(keys), want)
    assert torch.equal(_captured(S.stable_argsort, keys), want)


def test_bound_limits_the_rounds_and_ties_keep_input_order():
    keys = torch.tensor([3, 1, 3, 0, 1, 3, 2, 0])
    want = torch.tensor([3, 7, 1, 4, 6, 0, 2, 5])
    assert torch.equal(_captured(S.stable_argsort, keys, 3), want)
    # the bound sets the rounds: two bits cannot order a key of 4 (100b), three can
    assert _captured(S.stable_argsort, torch.tensor([4, 1]), 3).tolist() == [0, 1]
    assert _captured(S.stable_argsort, torch.tensor([4, 1]), 4).tolist() == [1, 0]
    assert _captured(S.stable_argsort, torch.zeros(0, dtype=torch.long)).numel() == 0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 9)), max_size=200))
def test_lexsort_orders_by_major_then_minor_then_index(pairs):
    major = torch.tensor([p[0] for p in pairs], dtype=torch.long)
    minor = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    want = sorted(range(len(pairs)), key=lambda i: (pairs[i][0], pairs[i][1], i))
    assert S.lexsort(major, minor).tolist() == want
    assert _captured(S.lexsort, major, minor).tolist() == want
