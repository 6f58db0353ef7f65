"""Export the whole detector (points in, boxes out) to ``torch.export`` and ONNX.

* :class:`~parta2.export.graph.DetectorGraph`: a trained model as one ``nn.Module``
  ``points (N, 4) -> boxes (K, 7), scores (K,), labels (K,)``, voxelisation to final NMS;
* :func:`~parta2.export.exporter.export_detector`: writes it as a ``torch.export`` program
  (``.pt2``) or an ONNX model (``.onnx``) with dynamic N and K;
* :class:`~parta2.export.runtime.ExportedDetector`: runs an exported file on ONNX Runtime,
  OpenVINO or torch, with :class:`~parta2.engine.inference.Detector`'s ``detect``.

docs/export.md says what was rewritten for the graph and why.
"""

from parta2.export.graph import DetectorGraph

__all__ = ["DetectorGraph"]
