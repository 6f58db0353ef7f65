"""Fixtures of the model tests (helpers live in ``model_testkit``).

The machine running the tests is shared: torch with several threads on
contended cores can be ~50x slower than one thread (OpenMP spin-waits), so
every model test runs single-threaded (``single_thread``, autouse).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from model_testkit import SCENE_BOXES, SCENE_LABELS, make_batch, surface_frame  # noqa: E402


@pytest.fixture(autouse=True)
def single_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def scene_batch():
    """One training batch of the small scene (3 cars, 1 pedestrian)."""
    return make_batch([surface_frame(SCENE_BOXES, SCENE_LABELS)], training=True)
