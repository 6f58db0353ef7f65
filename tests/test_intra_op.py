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
