"""Suite-wide collection order: ``slow`` tests first.

``make test`` runs two xdist workers that take tests in collection order. A minutes-long
test collected last would run alone at the end while the other worker idles; started
first, the long tests overlap each other and the short ones fill the gaps.
"""

from __future__ import annotations


def pytest_collection_modifyitems(session, config, items):
    slow = [item for item in items if item.get_closest_marker("slow") is not None]
    if slow:
        rest = [item for item in items if item.get_closest_marker("slow") is None]
        items[:] = slow + rest
