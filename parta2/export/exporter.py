"""Write a trained detector as one ``torch.export`` program (``.pt2``) or ONNX model.

Both take ``points`` (N, 4) float32 (x, y, z, intensity, LiDAR frame; N >= 1 dynamic) and
return ``boxes`` (K, 7) float32, ``scores`` (K,) float32, ``labels`` (K,) int64 (1..K
classes, ``class_names[k - 1]``), K dynamic, by descending score. The whole test path is
inside: range crop, voxelisation, sparse UNet, heads, proposal NMS, RoI-aware pooling, part
aggregation, refinement and final NMS (:class:`~parta2.export.graph.DetectorGraph`, the
sparse convolutions on the gather engine).

Metadata (``parta2.json``: format version, class names, the checkpoint's config) travels
in the file: ONNX ``metadata_props``, ``.pt2`` extra files; :mod:`parta2.export.runtime`
reads it.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from pathlib import Path

import torch
from torch import nn

from parta2.engine.checkpoint import new_file_mode
from parta2.engine.config import Config, config_to_dict
from parta2.export.graph import DetectorGraph

__all__ = ["FORMATS", "export_detector", "example_points", "METADATA_KEY", "graph_metadata"]

FORMATS = ("onnx", "torch-export")
METADATA_KEY = "parta2.json"
FORMAT_VERSION = 1
INPUT_NAMES = ["points"]
OUTPUT_NAMES = ["boxes", "scores", "labels"]


def example_points(cfg: Config, num: int = 4096, seed: int = 0) -> torch.Tensor:
    """(num, 4) float32 points spread over the config's range: the tracing example (its
    values do not shape the graph; every size that follows from them stays symbolic)."""
    g = torch.Generator().manual_seed(seed)
    r = torch.tensor(cfg.data.point_cloud_range, dtype=torch.float32)
    xyz = r[:3] + torch.rand(num, 3, generator=g) * (r[3:] - r[:3])
    return torch.cat([xyz, torch.rand(num, 1, generator=g)], dim=1)


def graph_metadata(cfg: Config, class_names: list[str]) -> dict:
    from parta2.version import __version__

    return {"format_version": FORMAT_VERSION, "parta2_version": __version__,
            "class_names": list(class_names), "inputs": {"points": "(N, 4) float32 x y z intensity, LiDAR frame"},
            "outputs": {"boxes": "(K, 7) float32 x y z dx dy dz heading, LiDAR frame",
                        "scores": "(K,) float32", "labels": "(K,) int64, 1..len(class_names)"},
            "config": config_to_dict(cfg)}


def _export_program(model: nn.Module, cfg: Config, example: torch.Tensor):
    from parta2 import sparse as sp

    graph = DetectorGraph(model.cpu().float(), cfg.data).eval()
    n = torch.export.Dim("num_points", min=2)
    with sp.use_backend("gather"), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.export.export(graph, (example,), dynamic_shapes=({0: n},), strict=False)


def export_detector(model: nn.Module, cfg: Config, fmt: str, out: str | Path,
                    example: torch.Tensor | None = None) -> Path:
    """Export ``model`` (a trained :class:`~parta2.model.parta2.PartA2`, moved to the CPU in
    float32) with the data settings of ``cfg`` to ``out`` as ``fmt`` (``"onnx"`` or
    ``"torch-export"``). The file is written atomically. Returns ``out``."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    out = Path(out)
    example = example_points(cfg) if example is None else example
    ep = _export_program(model, cfg, example)
    meta = json.dumps(graph_metadata(cfg, list(model.class_names)))
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        if fmt == "torch-export":
            torch.export.save(ep, tmp, extra_files={METADATA_KEY: meta})
        else:
            _save_onnx(ep, example, tmp, meta)
        os.chmod(tmp, new_file_mode())  # mkstemp's 0600 would make a shared model file private
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _save_onnx(ep, example: torch.Tensor, path: str, meta: str) -> None:
    try:
        import onnx
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("ONNX export needs the deploy extra: pip install 'parta2[deploy]'") from e
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(ep, (example,), dynamo=True, input_names=INPUT_NAMES,
                                    output_names=OUTPUT_NAMES, verbose=False)
    proto = program.model_proto
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, meta
    onnx.save_model(proto, path)
