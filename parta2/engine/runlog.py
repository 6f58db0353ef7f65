"""The run folder's logs: ``log.txt``, ``metrics.jsonl`` and the PNG curves.

``metrics.jsonl`` holds one JSON object per line, appended as training goes:

* ``{"kind": "train", "epoch": e, "step": s, "lr": ..., "loss": {"total": ..,
  "seg": .., ...}, "grad_norm": .., "sec_per_step": .., "time": unix}`` every
  ``train.log_every`` steps (``epoch`` is 0-based, ``step`` the global step
  after the update, ``sec_per_step`` the wall time per step since the previous
  record, an evaluation in between included);
* ``{"kind": "eval", "epoch": e, "step": s, "metrics": {flat name: value}}``
  after each evaluation (names like ``Car/AP_R40/3d/moderate``).

On ``--resume`` the lines past the checkpoint's step are dropped first
(:meth:`RunLog.truncate_after`), so the file reads as one uninterrupted run.
Only rank 0 writes; other ranks get a RunLog with ``enabled=False``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from tqdm import tqdm

__all__ = ["RunLog", "read_metrics", "plot_curves"]


def read_metrics(path: str | Path) -> list[dict]:
    """The records of a ``metrics.jsonl`` (a torn last line is ignored)."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class RunLog:
    """Appends to ``RUN/log.txt`` and ``RUN/metrics.jsonl``; echoes messages above the bar."""

    def __init__(self, run_dir: Path, enabled: bool = True, echo: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self.echo = echo
        self.log_path = self.run_dir / "log.txt"
        self.metrics_path = self.run_dir / "metrics.jsonl"
        if enabled:
            self.run_dir.mkdir(parents=True, exist_ok=True)

    def info(self, message: str) -> None:
        """A timestamped line in log.txt, echoed to the terminal (above any tqdm bar)."""
        if not self.enabled:
            return
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        with open(self.log_path, "a") as f:
            f.write(f"{stamp} {message}\n")
        if self.echo:
            tqdm.write(message)

    def record(self, record: dict) -> None:
        """Append one JSON line to metrics.jsonl."""
        if not self.enabled:
            return
        record = {**record, "time": round(time.time(), 3)}
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")

    def truncate_after(self, step: int) -> None:
        """Drop metrics.jsonl records with ``step > step`` (a resumed run redoes them)."""
        if not self.enabled or not self.metrics_path.is_file():
            return
        kept = [r for r in read_metrics(self.metrics_path) if int(r.get("step", 0)) <= step]
        tmp = self.metrics_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        tmp.replace(self.metrics_path)

    def plot(self) -> list[Path]:
        """Redraw ``loss.png`` and ``ap.png`` from metrics.jsonl; returns the files written."""
        if not self.enabled:
            return []
        return plot_curves(read_metrics(self.metrics_path), self.run_dir)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def plot_curves(records: list[dict], out_dir: Path, ap_keys: list[str] | None = None) -> list[Path]:
    """Loss terms vs step (``loss.png``, log scale) and AP vs epoch (``ap.png``).

    Args:
        records: metrics.jsonl records.
        ap_keys: eval metric names to draw; default every ``*/AP_R40/3d/moderate``
            and ``*/AP_R40/bev/moderate`` key present.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    train = [r for r in records if r.get("kind") == "train"]
    if train:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        names = sorted({k for r in train for k in r.get("loss", {})}, key=lambda k: k != "total")
        for name in names:
            pts = [(r["step"], r["loss"][name]) for r in train if _finite(r["loss"].get(name))]
            pts = [(s, v) for s, v in pts if v > 0]
            if pts:
                ax.plot(*zip(*pts), label=name, lw=2.0 if name == "total" else 1.0)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        ax.set_title("training losses")
        fig.tight_layout()
        path = Path(out_dir) / "loss.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    evals = [r for r in records if r.get("kind") == "eval" and r.get("metrics")]
    if evals:
        keys = ap_keys or sorted(
            k for k in evals[-1]["metrics"]
            if k.endswith("/AP_R40/3d/moderate") or k.endswith("/AP_R40/bev/moderate")
        )
        if keys:
            fig, ax = plt.subplots(figsize=(8, 4.5))
            for key in keys:
                pts = [(r["epoch"] + 1, r["metrics"][key]) for r in evals
                       if _finite(r["metrics"].get(key))]
                if pts:
                    ax.plot(*zip(*pts), marker="o", label=key)
            ax.set_xlabel("epoch")
            ax.set_ylabel("AP (%)")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
            ax.set_title("validation AP")
            fig.tight_layout()
            path = Path(out_dir) / "ap.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written
