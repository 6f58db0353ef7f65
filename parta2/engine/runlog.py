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

One writer per run folder: :class:`RunLock` holds ``RUN/.lock`` (the holder's
pid and host inside, an exclusive ``fcntl.flock`` on it while the run lives,
so a lock left by a killed process is free and is recognised as stale).
:func:`clean_stale_temporaries` removes what an interrupted atomic write left
behind (``checkpoints/.last.pt.*.tmp``, ``metrics.jsonl.tmp``); it is called
with the lock held, so no live writer owns them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from pathlib import Path

from tqdm import tqdm

from parta2.errors import Parta2Error

try:  # POSIX; elsewhere the lock falls back to O_EXCL + a pid check
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = ["RunLog", "RunLock", "RunLockedError", "clean_stale_temporaries", "read_metrics",
           "plot_curves", "format_bytes"]

LOCK_NAME = ".lock"
"""The lock file of a run folder (``RUN/.lock``)."""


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
    """Appends to ``RUN/log.txt`` and ``RUN/metrics.jsonl``; echoes messages above the bar.

    ``deferred=True``: nothing is written (the folder is not even created) until
    :meth:`open`; :meth:`info` lines before it are echoed and kept for log.txt
    (training validates its config and checkpoint before it touches the folder).
    """

    def __init__(self, run_dir: Path, enabled: bool = True, echo: bool = True,
                 deferred: bool = False) -> None:
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self.echo = echo
        self.log_path = self.run_dir / "log.txt"
        self.metrics_path = self.run_dir / "metrics.jsonl"
        self._pending: list[str] | None = [] if deferred else None
        if enabled and not deferred:
            self.run_dir.mkdir(parents=True, exist_ok=True)

    def open(self) -> None:
        """Create the folder and write the lines logged while deferred."""
        if not self.enabled or self._pending is None:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        pending, self._pending = self._pending, None
        if pending:
            with open(self.log_path, "a") as f:
                f.write("".join(pending))

    def info(self, message: str, echo: bool = True) -> None:
        """A timestamped line in log.txt, echoed to the terminal (above any tqdm bar)
        unless ``echo`` is False (a message the caller reports itself)."""
        if not self.enabled:
            return
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        if self._pending is not None:
            self._pending.append(f"{stamp} {message}\n")
        else:
            with open(self.log_path, "a") as f:
                f.write(f"{stamp} {message}\n")
        if self.echo and echo:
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


def format_bytes(n: int) -> str:
    """``1536`` -> ``1.5 KB`` (powers of 1024)."""
    value = float(n)
    for unit in ("bytes", "KB", "MB", "GB"):
        if value < 1024 or unit == "GB":
            return f"{int(value)} bytes" if unit == "bytes" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} GB"  # pragma: no cover


# --------------------------------------------------------------------------- one writer


class RunLockedError(Parta2Error):
    """Another live process holds the run folder's lock."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists, owned by someone else
    return True


def _read_holder(path: Path) -> tuple[int | None, str]:
    """(pid, host) named in a lock file (None, "") if unreadable."""
    try:
        fields = path.read_text().split()
        return int(fields[0]), (fields[1] if len(fields) > 1 else "")
    except (OSError, ValueError, IndexError):
        return None, ""


class RunLock:
    """An exclusive lock on a run folder: ``RUN/.lock`` holding ``"<pid> <host> <time>"``.

    :meth:`acquire` opens (creating) the file and takes an exclusive non-blocking
    ``fcntl.flock``: the kernel drops it when the holder dies, however it dies, so
    a lock file whose flock is free is stale (left by a killed run) and is taken
    over, and one that is held names a live writer, which is refused. Without
    ``fcntl`` (Windows) the file is created with ``O_CREAT | O_EXCL`` and a lock
    naming a pid that is not running on this host is stale. :meth:`release`
    (also a context manager) removes the file.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None
        self.acquired_at: float | None = None

    def _refuse(self, pid: int | None, host: str) -> RunLockedError:
        who = f"process {pid}" if pid is not None else "another process"
        if host and host != socket.gethostname():
            who += f" on {host}"
        return RunLockedError(
            f"{self.path.parent} is in use by {who} (lock file {self.path}); wait for it to "
            "finish, stop it, or choose another --out")

    def acquire(self) -> str | None:
        """Take the lock; returns a note when a stale lock was replaced (else None).

        Raises:
            RunLockedError: a live process holds it (its pid in the message).
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        note = self._acquire_flock() if fcntl is not None else self._acquire_excl()
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"{os.getpid()} {socket.gethostname()} {time.time():.3f}\n".encode())
        os.fsync(self._fd)
        self.acquired_at = time.time()
        return note

    def _acquire_flock(self) -> str | None:
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise self._refuse(*_read_holder(self.path)) from None
            try:  # the holder may have removed the file between our open and flock
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            self._fd = fd
            pid, host = _read_holder(self.path)
            if pid is None:
                return None
            where = f" on {host}" if host and host != socket.gethostname() else ""
            return (f"replaced a stale lock of process {pid}{where} ({self.path}: that run "
                    "ended without releasing it)")
        raise RunLockedError(f"{self.path}: cannot take the lock (it keeps changing)")

    def _acquire_excl(self) -> str | None:  # pragma: no cover - exercised on Windows only
        note = None
        for _ in range(10):
            try:
                self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                return note
            except FileExistsError:
                pid, host = _read_holder(self.path)
                if pid is not None and (host not in ("", socket.gethostname())
                                        or _pid_alive(pid)):
                    raise self._refuse(pid, host) from None
                note = f"replaced a stale lock of process {pid} ({self.path}: not running)"
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass
        raise RunLockedError(f"{self.path}: cannot take the lock (it keeps changing)")

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def clean_stale_temporaries(run_dir: str | Path, older_than: float | None = None
                            ) -> tuple[int, int]:
    """Remove the temporaries of interrupted atomic writes in a run folder.

    Only parta2's own names: ``checkpoints/.<name>.pt.<random>.tmp``
    (``engine.checkpoint``'s temp files) and ``metrics.jsonl.tmp``
    (:meth:`RunLog.truncate_after`). Call it with the run's :class:`RunLock` held
    (no live writer then); ``older_than`` (a ``time.time()``) spares files modified
    after it. Returns ``(files removed, bytes freed)``.
    """
    run_dir = Path(run_dir)
    candidates = list((run_dir / "checkpoints").glob(".*.pt.*.tmp"))
    candidates += [p for p in (run_dir / "metrics.jsonl.tmp",) if p.exists()]
    files = size = 0
    for path in candidates:
        try:
            st = path.stat()
            if not path.is_file() or (older_than is not None and st.st_mtime > older_than):
                continue
            path.unlink()
        except FileNotFoundError:
            continue
        files, size = files + 1, size + st.st_size
    return files, size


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
