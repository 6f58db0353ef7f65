"""Run an exported detector file: ONNX Runtime, OpenVINO or torch, behind ``Detector``'s API.

>>> from parta2.export.runtime import ExportedDetector
>>> det = ExportedDetector("model.onnx")                 # backend from the suffix
>>> det = ExportedDetector("model.onnx", backend="openvino", num_threads=2)
>>> out = det.detect(points)                            # (N, 4) LiDAR frame, as Detector

The points are prepared exactly as :class:`~parta2.engine.inference.Detector` prepares
them (NaN/inf rows dropped with a warning, the camera-FOV crop when a calibration is given
and the config crops, 0 detections with the reason when no point is left); the file then
runs on the backend. ``Detections`` carry boxes, scores, labels and names (the per-point
stage-I outputs are not graph outputs: None).

Backends (optional extra ``pip install 'parta2[deploy]'``): ``"onnxruntime"``
(``.onnx``), ``"openvino"`` (``.onnx``, read by OpenVINO's ONNX frontend), ``"torch"``
(``.pt2``, ``torch.export.load``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from parta2.engine.config import config_from_dict
from parta2.engine.inference import Detector
from parta2.errors import CheckpointError
from parta2.export.exporter import METADATA_KEY
from parta2.structures import Detections, Frame

__all__ = ["BACKENDS", "ExportedDetector", "read_metadata", "runtime_available"]

BACKENDS = ("onnxruntime", "openvino", "torch")


def runtime_available(backend: str) -> bool:
    """Whether ``backend``'s runtime (and, for ONNX files, ``onnx``) imports."""
    import importlib.util

    need = {"onnxruntime": ["onnxruntime", "onnx"], "openvino": ["openvino", "onnx"],
            "torch": ["torch"]}[backend]
    return all(importlib.util.find_spec(m) is not None for m in need)


def _default_backend(path: Path) -> str:
    return "torch" if path.suffix == ".pt2" else "onnxruntime"


def read_metadata(path: str | Path) -> dict:
    """The ``parta2.json`` metadata of an exported file (``.onnx`` or ``.pt2``)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such exported model file")
    if path.suffix == ".pt2":
        import zipfile

        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.endswith(f"extra/{METADATA_KEY}")]
            if not names:
                raise CheckpointError(f"{path}: not a parta2 export (no {METADATA_KEY})")
            return json.loads(z.read(names[0]))
    try:
        import onnx
    except ImportError as e:
        raise ImportError("reading .onnx files needs the deploy extra: "
                          "pip install 'parta2[deploy]'") from e
    model = onnx.load(str(path), load_external_data=False)
    for prop in model.metadata_props:
        if prop.key == METADATA_KEY:
            return json.loads(prop.value)
    raise CheckpointError(f"{path}: not a parta2 export (no {METADATA_KEY} metadata)")


class _Runner:
    """``points (N, 4) float32 numpy -> (boxes, scores, labels) numpy`` on one backend."""

    def __init__(self, path: Path, backend: str, num_threads: int | None):
        self.backend = backend
        if backend == "onnxruntime":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            if num_threads:
                opts.intra_op_num_threads = int(num_threads)
                opts.inter_op_num_threads = 1
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            self.input = self.session.get_inputs()[0].name
        elif backend == "openvino":
            import openvino as ov

            # float32 everywhere: the CPU plugin may otherwise pick bf16 / f16 kernels
            config = {"INFERENCE_PRECISION_HINT": "f32"}
            if num_threads:
                config["INFERENCE_NUM_THREADS"] = int(num_threads)
            self.compiled = ov.Core().compile_model(str(path), "CPU", config)
        elif backend == "torch":
            self.module = torch.export.load(str(path)).module()
            self.num_threads = num_threads
        else:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.backend == "onnxruntime":
            return tuple(self.session.run(None, {self.input: points}))
        if self.backend == "openvino":
            res = self.compiled([points])
            return tuple(res[out] for out in self.compiled.outputs)
        with torch.no_grad():
            if self.num_threads:
                previous = torch.get_num_threads()
                torch.set_num_threads(int(self.num_threads))
            try:
                out = self.module(torch.from_numpy(points))
            finally:
                if self.num_threads:
                    torch.set_num_threads(previous)
        return tuple(t.numpy() for t in out)


class ExportedDetector(Detector):
    """An exported detector file with :class:`Detector`'s ``prepare`` / ``detect``.

    Args:
        path: a ``parta2 export`` file (``.onnx`` or ``.pt2``).
        backend: ``"onnxruntime"``, ``"openvino"`` or ``"torch"`` (default: ``torch`` for
            ``.pt2``, ``onnxruntime`` otherwise).
        num_threads: the runtime's intra-op threads (None: its default).
    """

    def __init__(self, path: str | Path, backend: str | None = None,
                 num_threads: int | None = None):
        path = Path(path)
        self.path = path
        self.metadata = read_metadata(path)
        self.cfg = config_from_dict(self.metadata["config"])
        self.backend = backend or _default_backend(path)
        if self.backend == "torch" and path.suffix != ".pt2":
            raise ValueError(f"{path}: the torch backend runs .pt2 (torch.export) files")
        if self.backend != "torch" and path.suffix == ".pt2":
            raise ValueError(f"{path}: {self.backend} runs .onnx files")
        self.model = None
        self.device = torch.device("cpu")
        self.runner = _Runner(path, self.backend, num_threads)

    @property
    def class_names(self) -> list[str]:
        return list(self.metadata["class_names"])

    def _run(self, frame: Frame) -> Detections:
        pts = np.ascontiguousarray(frame.points[:, :4], dtype=np.float32)
        if len(pts) < 2:  # the graph's smallest input; a lone point is padded by a copy
            pts = np.concatenate([pts, pts])
        boxes, scores, labels = self.runner(pts)
        return Detections(boxes=torch.as_tensor(np.asarray(boxes, np.float32)).reshape(-1, 7),
                          scores=torch.as_tensor(np.asarray(scores, np.float32)).reshape(-1),
                          labels=torch.as_tensor(np.asarray(labels, np.int64)).reshape(-1),
                          names=self.class_names)
