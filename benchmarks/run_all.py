"""Run every ``benchmarks/bench_*.py`` and rewrite ``benchmarks/RESULTS.md``.

Each benchmark script exposes ``main() -> dict`` (figure name -> value) and
prints its own details. This driver runs each one in a fresh process (so peak
RSS figures are per benchmark), collects the dicts, and writes one Markdown
file with the machine, torch version and thread count at the top.

Usage: ``python benchmarks/run_all.py [--skip NAME,...] [NAME ...]`` (names
without ``bench_``; default: all). ``make bench`` runs it. Anything below the
line ``<!-- notes -->`` in the existing RESULTS.md is kept.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "RESULTS.md"
NOTES_MARK = "<!-- notes -->"

_DRIVER = """
import importlib.util, json, sys
script, out_json = sys.argv[1], sys.argv[2]
sys.argv = [script]
spec = importlib.util.spec_from_file_location("bench", script)
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
result = mod.main()
with open(out_json, "w") as fh:
    json.dump(result if isinstance(result, dict) else {"result": result}, fh, default=str)
"""


def machine_description() -> dict:
    import torch

    from parta2.machine import cpu_name

    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def run_one(script: Path) -> tuple[dict | None, str, float]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
        out_json = tmp.name
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(script), out_json],
        capture_output=True,
        text=True,
        cwd=HERE.parent,
    )
    elapsed = time.perf_counter() - start
    log = proc.stdout + (("\n" + proc.stderr) if proc.returncode else "")
    result = None
    if proc.returncode == 0:
        with open(out_json) as fh:
            result = json.load(fh)
    os.unlink(out_json)
    return result, log, elapsed


def main(argv: list[str]) -> int:
    scripts = sorted(HERE.glob("bench_*.py"))
    skip: set[str] = set()
    if argv and argv[0] == "--skip":
        skip = {f"bench_{n.strip().removeprefix('bench_')}.py" for n in argv[1].split(",")}
        argv = argv[2:]
    if argv:
        wanted = {f"bench_{n.removeprefix('bench_').removesuffix('.py')}.py" for n in argv}
        scripts = [s for s in scripts if s.name in wanted]
    machine = machine_description()
    lines = [
        "# Benchmark results",
        "",
        "Written by `make bench` (`python benchmarks/run_all.py`); every figure is the",
        "median of several runs unless the script says otherwise.",
        "",
        "| machine | |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in machine.items()],
        "",
    ]
    failed = 0
    for script in scripts:
        if script.name in skip:
            lines += [f"## {script.stem}", "", "not run in this pass (`--skip`).", ""]
            continue
        print(f"== {script.name}", flush=True)
        result, log, elapsed = run_one(script)
        print(log, flush=True)
        lines += [f"## {script.stem}", "", f"`python benchmarks/{script.name}` ({elapsed:.0f} s)", ""]
        if result is None:
            failed += 1
            lines += ["**failed**:", "", "```", log.strip()[-3000:], "```", ""]
            continue
        lines += ["| figure | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in result.items()]
        lines += ["", "<details><summary>output</summary>", "", "```", log.strip(), "```", "",
                  "</details>", ""]
    if not argv:
        notes = ""
        if RESULTS.exists() and NOTES_MARK in RESULTS.read_text():
            notes = RESULTS.read_text().split(NOTES_MARK, 1)[1]
        RESULTS.write_text("\n".join(lines) + "\n" + NOTES_MARK + notes)
        print(f"wrote {RESULTS}")
    else:
        print("\n".join(lines))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
