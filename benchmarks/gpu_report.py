"""Put the figures of a ``benchmarks/gpu_check.sh`` run into benchmarks/RESULTS.md.

``python benchmarks/gpu_report.py OUT RESULTS.md``: reads ``OUT/device.txt``,
``OUT/steps.txt``, the bench logs and ``OUT/cuda_vs_cpu.json``, and writes a Markdown block
between ``<!-- gpu-check:begin -->`` and ``<!-- gpu-check:end -->`` in the notes of
RESULTS.md (the block is added at the top of the notes the first time).
"""

from __future__ import annotations

import datetime
import json
import re
import sys
from pathlib import Path

BEGIN, END = "<!-- gpu-check:begin -->", "<!-- gpu-check:end -->"
NOTES = "## Notes (hand-written; kept by `run_all.py`)"
FIGURES = ("infer_ms_per_frame", "infer_ms_backbone", "infer_ms_rpn", "infer_ms_roi_head",
           "train_s_per_frame", "peak_cuda_mb")


def _figures(log: Path) -> dict[str, str]:
    if not log.is_file():
        return {}
    found = {}
    for line in log.read_text().splitlines():
        m = re.match(r"^(\w+): (.+)$", line)
        if m and m.group(1) in FIGURES:
            found[m.group(1)] = m.group(2)
    return found


def block(out: Path) -> str:
    device = (out / "device.txt").read_text().strip() if (out / "device.txt").is_file() else "?"
    steps = (out / "steps.txt").read_text().strip() if (out / "steps.txt").is_file() else ""
    lines = [BEGIN, f"- **GPU check ({datetime.date.today()}, `bash benchmarks/gpu_check.sh`).** "
             f"Device: {device.replace(chr(10), '; ')}.", "",
             "  | step | result |", "  |---|---|"]
    for s in steps.splitlines():
        name, rc, secs = s.split()
        lines.append(f"  | {name} | {'pass' if rc == 'rc=0' else 'FAIL (' + rc + ')'}, "
                     f"{secs.split('=')[1]} s |")
    for name, title in (("bench_detector", "paper anchor config"),
                        ("bench_openpcdet", "OpenPCDet PartA2")):
        figs = _figures(out / f"{name}.log")
        if figs:
            lines += ["", f"  {title} at KITTI scale on the GPU: " + ", ".join(
                f"{k} {v}" for k, v in figs.items())]
    eq = out / "cuda_vs_cpu.json"
    if eq.is_file():
        rep = json.loads(eq.read_text())
        for r in rep["results"]:
            worst = max(max(f["point_features_rel"], f["seg_scores_rel"]) for f in r["frames"])
            paired = sum(f["detections_paired"] for f in r["frames"])
            total = sum(max(f["detections"]) for f in r["frames"])
            lines.append(f"  CUDA vs CPU, {r['variant']}: stage-I features max rel. diff "
                         f"{worst:.2g}, detections paired at 3D IoU 0.99: {paired}/{total}")
    lines.append(END)
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    out, results = Path(argv[0]), Path(argv[1])
    text = results.read_text()
    new = block(out)
    if BEGIN in text and END in text:
        text = text[: text.index(BEGIN)] + new + text[text.index(END) + len(END):]
    elif NOTES in text:
        text = text.replace(NOTES, NOTES + "\n\n" + new, 1)
    else:
        text += "\n" + new + "\n"
    results.write_text(text)
    print(new)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
