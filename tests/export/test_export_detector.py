"""The whole detector exported (torch.export, ONNX) against the eager model.

One small random-weight model per variant (the demo's Part-A2-anchor and the small
Part-A2-free, scores thresholded at 0 so that every stage has work) is exported once; its
detections on simulated frames of varied
size (a near-empty one and a full 64-beam sweep included) must match the eager model's:
same count, 3D IoU >= 0.999 pairwise (or every box parameter within 1 mm + 1e-5 relative:
``parta2.export.compare``), scores within 1e-4, same labels. ONNX Runtime and
OpenVINO tests skip when those optional runtimes are absent (``pip install -e ".[deploy]"``).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from parta2.engine.config import load_config
from parta2.engine.inference import Detector
from parta2.engine.precise_bn import calibrate_bn_in_eval
from parta2.export.compare import box_counts, matched_boxes
from parta2.model.builder import build_model as build_parta2

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = {"anchor": ROOT / "configs" / "parta2_car_synth_demo.yaml",
           "free": ROOT / "configs" / "parta2_free_synth_small.yaml"}
# one worker takes the whole module (make test: --dist loadgroup), so each export runs once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("export")]


def _has(*modules: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in modules)


def frames() -> list[np.ndarray]:
    """Simulated frames: near-empty (40 points), 16-beam, 32-beam, a full 64-beam sweep."""
    from parta2.data.synthetic.simulate import simulate_frame

    full = simulate_frame(seed=5, index=0).points
    gen = np.random.default_rng(0)
    out = [full[gen.choice(len(full), 40, replace=False)],
           simulate_frame(seed=5, index=1, beams=16).points,
           simulate_frame(seed=5, index=2, beams=32).points, full]
    return [np.ascontiguousarray(p, dtype=np.float32) for p in out]


# Random weights give every RoI with no points inside the same score; among boxes tied to
# this many digits the NMS order (so which of them survive) is the runtime's rounding.
TIE_TOL = 1e-6


def assert_same_detections(ref, boxes, scores, labels, where: str) -> None:
    """Box for box: the same count, 3D IoU >= 0.999 (or parameters within 1 mm + 1e-5
    relative) pairwise, scores within 1e-4, labels. Boxes whose score ties another's
    (``TIE_TOL``) need only come in the same number per score and label."""
    scores, labels = torch.as_tensor(scores).reshape(-1), torch.as_tensor(labels).reshape(-1)
    k = scores.numel()
    assert k == len(ref.boxes), f"{where}: {k} boxes given, eager gave {len(ref.boxes)}"
    ref_s, out_s = ref.scores.double(), scores.double()
    tied = ((ref_s[:, None] - ref_s[None]).abs() <= TIE_TOL).sum(1) > 1
    for s, c in {(float(ref_s[i]), int(ref.labels[i])) for i in tied.nonzero().flatten()}:
        n_ref = int((((ref_s - s).abs() <= TIE_TOL) & (ref.labels == c)).sum())
        n_out = int((((out_s - s).abs() <= TIE_TOL) & (labels == c)).sum())
        assert n_out == n_ref, f"{where}: {n_out} boxes of score {s:.6f}, eager gave {n_ref}"
    strict = replace(ref, boxes=ref.boxes[~tied], scores=ref.scores[~tied],
                     labels=ref.labels[~tied])
    m = matched_boxes(strict, boxes, scores, labels)
    assert m == len(strict.boxes), \
        f"{where}: {m} of {len(strict.boxes)} untied eager boxes matched"


# Another runtime rounds differently (its GEMMs sum in another order), and a random-weight
# model is not smooth: a point crosses a voxel or RoI border, two near-equal scores swap in
# an NMS. Moving every point by 1 um (normal noise) leaves only 88 % (anchor) / 78 % (free)
# of the eager model's own boxes in place, measured on these frames and weights. So ONNX
# Runtime and OpenVINO are held to a share of exactly matching boxes no worse than that
# (measured: 96 % / 100 % and 94 % / 99.5 %); a wrong op would match next to none. The .pt2
# and the graph module (torch's own kernels) match box for box, and on a trained checkpoint
# every runtime does (benchmarks/bench_export.py --checkpoint, docs/export.md).
RUNTIME_SHARE = 0.75


def matched_share(pairs) -> float:
    """Over ``pairs`` of (eager Detections, (boxes, scores, labels)): the share of boxes that
    match one to one (3D IoU >= 0.999, |score| <= 1e-4, same label), of the larger count."""
    counts = [box_counts(ref, *out) for ref, out in pairs]
    return sum(m for m, _ in counts) / max(sum(n for _, n in counts), 1)


# the file and command checks do not depend on the variant: they run on one
ANCHOR_ONLY = pytest.mark.parametrize("detector", ["anchor"], indirect=True)


@pytest.fixture(scope="module", params=list(CONFIGS))
def detector(request) -> Detector:
    # the exported graph computes in float32 (the gather engine): so must its reference (the
    # demo config asks for bf16 GEMMs where the CPU has them)
    cfg = load_config(CONFIGS[request.param], ["model.roi_head.score_threshold=0.0",
                                               "model.proposal.test.score_threshold=0.0",
                                               "model.sparse_gemm=float32"])
    torch.manual_seed(0)
    model = build_parta2(cfg.model, cfg.class_names).eval()
    det = Detector(model, cfg)
    # BN statistics from one eval pass: at their init (mean 0, var 1) random weights shrink
    # activations to ~1e-7 and tie every score, so float rounding would decide the order.
    calibrate_bn_in_eval(model, lambda: det.detect(frames()[3]))
    return det


@pytest.fixture(scope="module")
def program(detector):
    from parta2.export.exporter import _export_program, example_points

    return _export_program(detector.model, detector.cfg, example_points(detector.cfg))


@pytest.fixture(scope="module")
def references(detector):
    return [(p, detector.detect(p)) for p in frames()]


def test_graph_module_equals_eager_model(detector, references):
    from parta2 import sparse as sp
    from parta2.export.graph import DetectorGraph

    graph = DetectorGraph(detector.model, detector.cfg.data)
    with sp.use_backend("gather"), torch.no_grad():
        for i, (pts, ref) in enumerate(references):
            assert_same_detections(ref, *graph(torch.from_numpy(pts)), f"frame {i}")
    assert sum(len(r.boxes) for _, r in references) > 0  # the comparison had boxes


def test_torch_export_program_equals_eager(program, references):
    module = program.module()
    with torch.no_grad():
        for i, (pts, ref) in enumerate(references):
            assert_same_detections(ref, *module(torch.from_numpy(pts)), f"frame {i}")


def _save(program, detector, fmt: str, path: Path) -> Path:
    from parta2.export import exporter

    meta = json.dumps(exporter.graph_metadata(detector.cfg, detector.class_names))
    if fmt == "torch-export":
        torch.export.save(program, path, extra_files={exporter.METADATA_KEY: meta})
    else:
        exporter._save_onnx(program, exporter.example_points(detector.cfg), str(path), meta)
    return path


def _fresh(code: str, *args: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], check=True,
                         capture_output=True, text=True, timeout=600)
    return out.stdout


@pytest.fixture(scope="module")
def pt2_file(program, detector, tmp_path_factory):
    return _save(program, detector, "torch-export", tmp_path_factory.mktemp("pt2") / "model.pt2")


@ANCHOR_ONLY
def test_pt2_runs_with_torch_only(pt2_file, references, tmp_path):
    path = pt2_file
    pts, ref = references[1]
    np.save(tmp_path / "points.npy", pts)
    code = """
        import sys, numpy as np, torch
        m = torch.export.load(sys.argv[1]).module()
        with torch.no_grad():
            b, s, l = m(torch.from_numpy(np.load(sys.argv[2])))
        np.save(sys.argv[3], np.concatenate([b.numpy(), s[:, None].numpy(), l[:, None].numpy()], 1))
        print("parta2" in sys.modules)
    """
    assert _fresh(code, str(path), str(tmp_path / "points.npy"), str(tmp_path / "out.npy")) \
        .strip() == "False"
    out = np.load(tmp_path / "out.npy")
    assert_same_detections(ref, out[:, :7], out[:, 7], out[:, 8], "fresh process")


@pytest.fixture(scope="module")
def onnx_file(program, detector, tmp_path_factory):
    if not _has("onnx", "onnxscript"):
        pytest.skip("ONNX export needs onnx and onnxscript (pip install -e '.[deploy]')")
    return _save(program, detector, "onnx", tmp_path_factory.mktemp("onnx") / "model.onnx")


@pytest.mark.skipif(not _has("onnxruntime"), reason="onnxruntime not installed")
def test_onnx_on_onnxruntime_equals_eager(onnx_file, references, tmp_path):
    from parta2.export.runtime import ExportedDetector

    det = ExportedDetector(onnx_file, "onnxruntime")
    runs = [(ref, det.detect(pts)) for pts, ref in references]
    share = matched_share([(ref, (d.boxes, d.scores, d.labels)) for ref, d in runs])
    print(f"onnxruntime: {share:.3f} of the boxes match eager")
    assert share >= RUNTIME_SHARE
    pts, ref = references[2]
    np.save(tmp_path / "points.npy", pts)
    code = """
        import sys, numpy as np, onnxruntime as ort
        s = ort.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
        b, sc, l = s.run(None, {"points": np.load(sys.argv[2])})
        np.save(sys.argv[3], np.concatenate([b, sc[:, None], l[:, None]], 1))
        print("parta2" in sys.modules, "torch" in sys.modules)
    """
    printed = _fresh(code, str(onnx_file), str(tmp_path / "points.npy"), str(tmp_path / "o.npy"))
    assert printed.split() == ["False", "False"]
    out = np.load(tmp_path / "o.npy")  # the same runtime on the same frame: the same boxes
    assert_same_detections(runs[2][1], out[:, :7], out[:, 7], out[:, 8], "fresh onnxruntime")


@pytest.mark.skipif(not _has("openvino"), reason="openvino not installed")
def test_onnx_on_openvino_equals_eager(onnx_file, references):
    from parta2.export.runtime import ExportedDetector

    det = ExportedDetector(onnx_file, "openvino")
    share = matched_share([(ref, (d.boxes, d.scores, d.labels))
                           for pts, ref in references for d in [det.detect(pts)]])
    print(f"openvino: {share:.3f} of the boxes match eager")
    assert share >= RUNTIME_SHARE


@ANCHOR_ONLY
def test_detect_command_runs_an_exported_file(pt2_file, detector, references, tmp_path, capsys):
    from parta2.cli import main
    from parta2.export.runtime import read_metadata

    path = pt2_file
    assert read_metadata(path)["class_names"] == detector.class_names
    pts, ref = references[2]
    pts.tofile(tmp_path / "frame.bin")
    assert main(["detect", "--checkpoint", str(path), str(tmp_path / "frame.bin"), "--out",
                 str(tmp_path / "det"), "--format", "json", "--threads", "2"]) == 0
    got = json.loads((tmp_path / "det" / "frame.json").read_text())
    assert_same_detections(ref, torch.tensor(got["boxes"]).reshape(-1, 7), got["scores"],
                           got["labels"], "parta2 detect")
    assert main(["detect", "--checkpoint", str(path), "--backend", "onnxruntime",
                 str(tmp_path / "frame.bin"), "--out", str(tmp_path / "det2")]) == 2
    assert "cannot run model.pt2" in capsys.readouterr().err


def test_export_command_refuses_bad_arguments(tmp_path, capsys):
    from parta2.cli import main

    assert main(["export", "--checkpoint", "x.pt", "--format", "onnx", "--out",
                 str(tmp_path / "m.pt2")]) == 2
    assert "writes a .onnx file" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--format",
                 "torch-export", "--out", str(tmp_path / "m.pt2")]) == 1
    assert "missing.pt" in capsys.readouterr().err
