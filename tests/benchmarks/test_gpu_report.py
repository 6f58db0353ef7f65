"""benchmarks/gpu_report.py: a GPU check's logs become one replaceable block of RESULTS.md
(the CUDA run itself needs a GPU; this checks what it writes)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("gpu_report", ROOT / "benchmarks" / "gpu_report.py")
gpu_report = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_report)


def _fake_run(out: Path, rc: int = 0) -> None:
    out.mkdir()
    (out / "device.txt").write_text("NVIDIA H100, 80 GiB\ntorch 2.13.0 cuda 12.6 NVIDIA H100\n")
    (out / "steps.txt").write_text(f"cuda_tests rc={rc} seconds=40\ncuda_vs_cpu rc=0 seconds=30\n")
    (out / "bench_detector.log").write_text("inference, 2 thread(s): ...\ninfer_ms_per_frame: 71.5\n"
                                            "train_s_per_frame: 0.31\npeak_cuda_mb: 2048\nvoxels: 1\n")
    frame = {"point_features_rel": 2e-6, "seg_scores_rel": 1e-6, "detections": [10, 10],
             "detections_paired": 10}
    (out / "cuda_vs_cpu.json").write_text(json.dumps(
        {"results": [{"variant": "anchor", "frames": [frame]}]}))


def test_block_is_written_once_and_replaced(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Benchmark results\n\n## Notes (hand-written; kept by `run_all.py`)\n\n- old\n")
    _fake_run(tmp_path / "a")
    assert gpu_report.main([str(tmp_path / "a"), str(results)]) == 0
    text = results.read_text()
    assert text.count(gpu_report.BEGIN) == 1 and "NVIDIA H100" in text
    assert "| cuda_tests | pass, 40 s |" in text and "infer_ms_per_frame 71.5" in text
    assert "peak_cuda_mb 2048" in text and "voxels" not in text.split(gpu_report.BEGIN)[1]
    assert "detections paired at 3D IoU 0.99: 10/10" in text and "- old" in text
    _fake_run(tmp_path / "b", rc=1)
    gpu_report.main([str(tmp_path / "b"), str(results)])
    text = results.read_text()
    assert text.count(gpu_report.BEGIN) == 1 and "FAIL (rc=1)" in text and "pass, 40 s" not in text
