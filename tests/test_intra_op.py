"""parta2.intra_op.at_most, and the blocks of small ops that run under it."""

from __future__ import annotations

import pytest
import torch

from parta2.intra_op import at_most


def test_at_most_caps_and_restores(two_threads):
    with at_most(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError, match="inside"):
        with at_most(1):
            raise RuntimeError("inside")
    assert torch.get_num_threads() == 2
    for unchanged in (at_most(None), at_most(3), at_most(1, "meta")):
        with unchanged:
            assert torch.get_num_threads() == 2


@pytest.mark.parametrize("cap,inside", [(1, 1), (None, 2)])
def test_the_proposal_layer_selects_on_small_ops_threads(two_threads, thread_spy, monkeypatch,
                                                          cap, inside):
    """On SMALL_OPS threads (1 by default); the knob is read at each call."""
    from parta2 import intra_op
    from parta2.model import proposal_layer as pl

    monkeypatch.setattr(intra_op, "SMALL_OPS", cap)
    seen = thread_spy(pl, "select_proposals")
    from parta2.model.config import NMSConfig

    layer = pl.ProposalLayer(pl.ProposalConfig(test=NMSConfig(9000, 100, 0.7, 0.0))).eval()
    g = torch.Generator().manual_seed(0)
    boxes = torch.cat([torch.rand(50, 3, generator=g) * 20, torch.full((50, 3), 2.0),
                       torch.rand(50, 1, generator=g)], 1)
    out = layer(boxes, torch.rand(50, generator=g), torch.ones(50, dtype=torch.int64),
                torch.zeros(50, dtype=torch.int64), 1)
    assert seen == [inside] and torch.get_num_threads() == 2
    assert int((out.roi_labels > 0).sum()) > 0


def test_side_by_side_runs_the_blocks_at_once_on_half_the_threads(two_threads):
    import threading

    from parta2.intra_op import side_by_side

    started = threading.Event()

    def first():
        assert started.wait(10), "the second block did not start while the first ran"
        return threading.get_ident(), torch.get_num_threads()

    def second():
        started.set()
        return threading.get_ident(), torch.get_num_threads(), torch.is_grad_enabled()

    with torch.no_grad():
        (id1, n1), (id2, n2, grad2) = side_by_side(first, second)
    assert id1 == threading.get_ident() and id2 != id1
    assert (n1, n2, grad2) == (1, 1, False)
    assert torch.get_num_threads() == 2
    with torch.inference_mode():
        _, inference = side_by_side(lambda: None, torch.is_inference_mode_enabled)
    assert inference


@pytest.mark.parametrize("case", ["one thread", "switched off", "meta", "nested"])
def test_side_by_side_runs_in_order_in_this_thread(two_threads, monkeypatch, case):
    import threading

    from parta2 import intra_op

    device = "meta" if case == "meta" else "cpu"
    if case == "one thread":
        torch.set_num_threads(1)
    if case == "switched off":
        monkeypatch.setattr(intra_op, "SIDE_BY_SIDE", False)
    order: list[int] = []

    def block(i):
        def run():
            order.append(i)
            return threading.get_ident()
        return run

    if case == "nested":
        (a, b), _ = intra_op.side_by_side(
            lambda: intra_op.side_by_side(block(1), block(2)), lambda: None)
    else:
        a, b = intra_op.side_by_side(block(1), block(2), device)
    assert order == [1, 2] and a == b


def test_side_by_side_errors(two_threads):
    import time

    from parta2.intra_op import side_by_side

    done = []

    def slow():
        time.sleep(0.2)
        done.append(True)

    def fail(message):
        def run():
            raise ValueError(message)
        return run

    with pytest.raises(ValueError, match="first"):
        side_by_side(fail("first"), slow)
    assert done == [True]  # the second block had ended
    with pytest.raises(ValueError, match="second"):
        side_by_side(lambda: None, fail("second"))
    assert torch.get_num_threads() == 2


def _blocks_in_child(queue):
    import threading

    from parta2.intra_op import side_by_side

    torch.set_num_threads(2)
    a, b = side_by_side(threading.get_ident, threading.get_ident)
    queue.put(a != b)


def test_side_by_side_after_a_fork(two_threads):
    """A forked child (a dataloader worker) has no helper thread: it starts its own."""
    import multiprocessing as mp

    from parta2.intra_op import side_by_side

    side_by_side(lambda: None, lambda: None)  # the parent's helper thread exists
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_blocks_in_child, args=(queue,))
    child.start()
    child.join(60)
    assert child.exitcode == 0 and queue.get(timeout=5) is True


@pytest.mark.parametrize("value,expected", [("0", False), ("1", True), (None, True)])
def test_side_by_side_environment_switch(value, expected):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "PARTA2_SIDE_BY_SIDE"}
    if value is not None:
        env["PARTA2_SIDE_BY_SIDE"] = value
    out = subprocess.run([sys.executable, "-c", "import parta2.intra_op as m; print(m.SIDE_BY_SIDE)"],
                         env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == str(expected)
