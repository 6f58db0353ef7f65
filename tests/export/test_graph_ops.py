"""Graph-capturable forms against the eager ones: NMS (parta2.geometry.nms.nms_bev_graph)."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from parta2.geometry import nms_bev, nms_bev_multiclass
from parta2.geometry.nms import nms_bev_graph


def _boxes(n: int, gen: torch.Generator, spread: float = 20.0) -> torch.Tensor:
    xy = torch.rand(n, 2, generator=gen) * spread
    return torch.cat([xy, torch.rand(n, 1, generator=gen), 1 + 3 * torch.rand(n, 3, generator=gen),
                      6.3 * torch.rand(n, 1, generator=gen)], 1)


@pytest.mark.parametrize("seed", range(12))
def test_graph_nms_keeps_what_greedy_nms_keeps(seed):
    gen = torch.Generator().manual_seed(seed)
    n = int(torch.randint(0, 400, (1,), generator=gen))
    boxes = _boxes(n, gen, spread=8.0 + seed)
    scores = torch.rand(n, generator=gen)
    labels = torch.randint(1, 4, (n,), generator=gen)
    for thr, post, pre in [(0.1, 50, None), (0.5, 1000, None), (0.01, 3, None), (0.3, 40, 100)]:
        assert torch.equal(nms_bev_graph(boxes, scores, thr, post, pre_max=pre),
                           nms_bev(boxes, scores, thr, pre_max=pre, post_max=post))
        assert torch.equal(nms_bev_graph(boxes, scores, thr, post, labels=labels, pre_max=pre),
                           nms_bev_multiclass(boxes, scores, labels, thr, pre_max=pre,
                                              post_max=post))


def test_graph_nms_by_hand():
    box = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0.3]])
    same = box.repeat(3, 1)  # identical boxes: only the best survives
    assert nms_bev_graph(same, torch.tensor([0.2, 0.9, 0.5]), 0.5, 10).tolist() == [1]
    touching = torch.cat([box, box + torch.tensor([[4.0, 0, 0, 0, 0, 0, 0]])])
    touching[:, 6] = 0  # sharing an edge: IoU 0, both kept
    assert nms_bev_graph(touching, torch.tensor([0.5, 0.6]), 0.0, 10).tolist() == [1, 0]
    empty = torch.zeros(0, 7)
    assert nms_bev_graph(empty, torch.zeros(0), 0.5, 10).tolist() == []
    assert nms_bev_graph(same, torch.ones(3), 0.5, 0).tolist() == []


def test_stable_descending_order_breaks_ties_by_index():
    from parta2.geometry.nms import stable_descending_order

    gen = torch.Generator().manual_seed(0)
    scores = torch.randint(0, 5, (300,), generator=gen).float() / 4  # many ties
    assert torch.equal(stable_descending_order(scores),
                       torch.sort(scores, descending=True, stable=True).indices)
    assert stable_descending_order(torch.zeros(0)).tolist() == []


@pytest.mark.skipif(not all(importlib.util.find_spec(m) for m in ("onnx", "onnxscript", "openvino")),
                    reason="needs onnx, onnxscript and openvino (pip install -e '.[deploy]')")
def test_stable_argsort_is_exact_on_openvino(tmp_path):
    """Keys up to 2**31 - 1 with ties: OpenVINO computes int64 in int32 and divides above
    2**24 through float32, so a `key * N + index` sort or a `% 2` radix came back wrong."""
    import openvino as ov

    from parta2.geometry.sort import stable_argsort

    class Sort(torch.nn.Module):
        def forward(self, keys):
            return stable_argsort(keys)

    gen = torch.Generator().manual_seed(0)
    keys = torch.cat([torch.randint(0, 2**31 - 1, (3000,), generator=gen),
                      torch.randint(2**24, 2**24 + 50, (3000,), generator=gen)])  # many ties
    ep = torch.export.export(Sort(), (keys,), dynamic_shapes=({0: torch.export.Dim("n", min=2)},))
    torch.onnx.export(ep, (keys,), str(tmp_path / "sort.onnx"), dynamo=True)
    model = ov.Core().compile_model(str(tmp_path / "sort.onnx"), "CPU")
    got = model([keys.numpy()])[model.outputs[0]]
    assert torch.equal(torch.from_numpy(got).long(), torch.sort(keys, stable=True).indices)
