"""Fixtures of the model tests (helpers live in ``model_testkit``).

The machine running the tests is shared: torch with several threads on
contended cores can be ~50x slower than one thread (OpenMP spin-waits), so
every model test runs single-threaded (``single_thread``, autouse).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from model_testkit import SCENE_BOXES, SCENE_LABELS, make_batch, surface_frame  # noqa: E402


@pytest.fixture(autouse=True)
def single_thread(torch_threads):
    torch_threads(1)


@pytest.fixture
def scene_batch():
    """One training batch of the small scene (3 cars, 1 pedestrian)."""
    return make_batch([surface_frame(SCENE_BOXES, SCENE_LABELS)], training=True)
