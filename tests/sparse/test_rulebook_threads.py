"""Rulebooks are built with ``rulebook.BUILD_THREADS`` intra-op threads on the CPU, and the
caller's thread count is back afterwards (also when the build raises)."""

from __future__ import annotations

import pytest
import torch

import parta2.sparse.rulebook as rbm
from parta2.sparse import SparseTensor


def _record_threads(monkeypatch) -> list[int]:
    seen: list[int] = []
    assemble = rbm._assemble

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return assemble(*args, **kwargs)

    monkeypatch.setattr(rbm, "_assemble", spy)
    return seen


def test_build_runs_on_one_thread_and_restores(sp, monkeypatch):
    seen = _record_threads(monkeypatch)
    x = sp.random_sparse((6, 16, 16), 1, 0.3, 4, torch.float32, seed=2)
    assert torch.get_num_threads() == 2  # the sparse tests' fixture
    rb = rbm.subm_rulebook(x, (3, 3, 3))
    rbm.conv_rulebook(x, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    rb.scatter_matrices(1 << 12, "out", torch.float32)
    assert seen == [1, 1] and torch.get_num_threads() == 2

    monkeypatch.setattr(rbm, "BUILD_THREADS", None)  # torch's own setting
    rbm.subm_rulebook(x, (3, 3, 3))
    assert seen[-1] == 2


def test_thread_count_restored_after_an_error(sp):
    x = sp.random_sparse((6, 16, 16), 1, 0.3, 4, torch.float32, seed=2)
    bad = SparseTensor(x.features, x.indices.clone(), (2, 16, 16), 1)  # z beyond the grid
    with pytest.raises(ValueError, match="out of range"):
        rbm.subm_rulebook(bad, (3, 3, 3))
    assert torch.get_num_threads() == 2
