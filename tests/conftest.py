"""Suite-wide collection order (``slow`` tests first) and the thread fixtures.

``make test`` runs two xdist workers that take tests in collection order. A minutes-long
test collected last would run alone at the end while the other worker idles; started
first, the long tests overlap each other and the short ones fill the gaps.
"""

from __future__ import annotations

import pytest
import torch


def pytest_collection_modifyitems(session, config, items):
    slow = [item for item in items if item.get_closest_marker("slow") is not None]
    if slow:
        rest = [item for item in items if item.get_closest_marker("slow") is None]
        items[:] = slow + rest


@pytest.fixture
def torch_threads():
    """``torch_threads(n)``: torch on ``n`` intra-op threads for the rest of the test; the
    count from before the test is back afterwards."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


@pytest.fixture
def two_threads(torch_threads):
    """torch on 2 intra-op threads inside the test (``make test`` runs on 1)."""
    torch_threads(2)


@pytest.fixture
def thread_spy(monkeypatch):
    """``thread_spy(module, name)``: replace ``module.name`` by a wrapper that records torch's
    intra-op thread count at each call; returns the list it appends to."""
    def install(module, name: str) -> list[int]:
        seen: list[int] = []
        real = getattr(module, name)

        def spy(*args, **kwargs):
            seen.append(torch.get_num_threads())
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, spy)
        return seen

    return install
