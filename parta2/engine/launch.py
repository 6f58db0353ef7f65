"""Train in several CPU processes from one call, without torchrun.

:func:`train_processes` spawns ``nprocs`` processes that join one gloo process group (a
``file://`` rendezvous in a temporary folder: no port to pick or to collide) and each run
:func:`parta2.engine.train.train` on its shard of the data, with
``threads`` intra-op threads each; it returns rank 0's :class:`TrainResult`. This is
``torchrun --nproc_per_node N -m parta2 train`` (``engine.distributed``) from Python, which
``parta2 demo`` uses on a multi-core CPU.

Why processes on one CPU: a training step is many small ops (rulebooks, gathers, scatters,
index ops) that gain little from a second thread, while two 1-thread processes each run
their own frame. Measured on a 2-core AMD EPYC Zen 5 with the demo config
(benchmarks/bench_train_layout.py): two 1-thread processes took 1.26 s per frame against
1.85 s for one 2-thread process (0.84 against 1.91 with bf16 GEMMs), and learnt as much per
frame (Car 3D AP 61.6 after 720 steps of 2 frames against 61.1 after 1440 steps of 1;
docs/synthetic-data.md). Each step sees ``nprocs`` frames (``train.batch_size`` per
process), so a run has ``nprocs`` times fewer steps over the same epochs.

Errors: a :class:`parta2.errors.Parta2Error` (or ``KeyboardInterrupt``) raised in a child
is raised again here, as it was, with the child's traceback as a note; any other failure of
a child becomes a ``Parta2Error`` that names the first rank to fail and carries its
traceback text. Ctrl-C: the children run in their own process groups, and this process
passes each SIGINT it gets (a terminal's Ctrl-C, a notebook's interrupt) on to them; the
first makes every child stop after the current step as ``parta2 train`` does (the stop is
agreed over processes, rank 0 writes ``last.pt``) and this returns its result, a second
aborts them.
"""

from __future__ import annotations

import datetime
import os
import pickle
import signal
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from parta2.engine.build import Components
from parta2.engine.checkpoint import atomic_write
from parta2.engine.config import Config
from parta2.engine.train import TrainResult, train
from parta2.errors import Parta2Error

__all__ = ["train_processes"]

@dataclass
class _Outcome:
    """What a training process leaves for the parent: rank 0's result, or a rank's error
    (``error`` None when the exception would not pickle; ``trace`` then carries it)."""

    result: TrainResult | None = None
    error: BaseException | None = None
    trace: str = ""
    failed_at: float = 0.0

    @property
    def failed(self) -> bool:
        return bool(self.trace)


def _portable(exc: BaseException) -> BaseException | None:
    """``exc`` if it survives a pickle round trip, else None."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - any failure means: send its text instead
        return None
    return exc


def _worker(rank: int, nprocs: int, threads: int, folder: str, cfg: Config, data_root: str,
            run_dir: str, components: Components | None, progress: bool,
            max_steps: int | None) -> None:
    """One training process: join the group, train, leave rank 0's result (or this rank's
    error) in ``folder`` as a pickle."""
    # its own process group: a terminal's Ctrl-C reaches the parent only, which forwards it
    # once (else a child would see it twice, which aborts)
    os.setpgrp()
    torch.set_num_threads(threads)
    os.environ["LOCAL_RANK"] = str(rank)
    outcome: _Outcome | None = None
    try:
        dist.init_process_group(
            "gloo", init_method=f"file://{Path(folder) / 'rendezvous'}", rank=rank,
            world_size=nprocs, timeout=datetime.timedelta(minutes=cfg.train.dist_timeout_min))
        result = train(cfg, data_root, run_dir, device="cpu", components=components,
                       max_steps=max_steps, progress=progress and rank == 0)
        outcome = _Outcome(result=result)
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, then re-raised
        outcome = _Outcome(error=_portable(exc), trace=traceback.format_exc(),
                           failed_at=time.time())
        raise
    finally:
        if outcome is not None and (rank == 0 or outcome.failed):
            # atomically: a peer's failure may SIGTERM this process while it writes
            atomic_write(Path(folder) / f"rank{rank}.pkl", lambda f: pickle.dump(outcome, f))
        if dist.is_initialized():
            dist.destroy_process_group()


def _read_outcomes(folder: Path, nprocs: int) -> dict[int, _Outcome]:
    """The outcome files the children wrote, by rank (one cut short is left out)."""
    out: dict[int, _Outcome] = {}
    for rank in range(nprocs):
        path = folder / f"rank{rank}.pkl"
        if path.is_file():
            try:
                with open(path, "rb") as f:
                    out[rank] = pickle.load(f)
            except (EOFError, pickle.UnpicklingError):
                pass
    return out


def train_processes(cfg: Config, data_root: str | Path, run_dir: str | Path, *, nprocs: int,
                    threads: int = 1, components: Components | None = None,
                    progress: bool = True, max_steps: int | None = None) -> TrainResult:
    """Train ``cfg`` in ``nprocs`` CPU processes of ``threads`` threads each (see the module
    doc); returns rank 0's result. ``nprocs`` 1 calls :func:`train` here, with the
    process's own thread count. ``components`` must pickle (tests pass stand-ins built
    from an importable module)."""
    if nprocs < 1 or threads < 1:
        raise Parta2Error(f"train_processes: nprocs and threads must be >= 1, got {nprocs}, "
                          f"{threads}")
    if nprocs == 1:
        return train(cfg, data_root, run_dir, device="cpu", components=components,
                     max_steps=max_steps, progress=progress)
    with tempfile.TemporaryDirectory(prefix="parta2-launch-") as tmp:
        folder = Path(tmp)
        args = (nprocs, threads, str(folder), cfg, str(data_root), str(run_dir), components,
                progress, max_steps)
        context = mp.start_processes(_worker, args=args, nprocs=nprocs, join=False,
                                     start_method="spawn")

        def forward_sigint(signum: int, frame: Any) -> None:
            # the children run in their own process groups: pass Ctrl-C on (the first
            # stops them after their step, a second aborts them, as in `parta2 train`)
            for proc in context.processes:
                if proc.is_alive() and proc.pid is not None:
                    os.kill(proc.pid, signal.SIGINT)

        main_thread = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, forward_sigint) if main_thread else None
        failure: Exception | None = None
        try:
            while not context.join():
                pass
        except Exception as exc:  # ProcessRaisedException / ProcessExitedException
            failure = exc
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, old)
        outcomes = _read_outcomes(folder, nprocs)
        errors = {r: o for r, o in outcomes.items() if o.failed}
        if errors:
            # the first rank to fail is the cause; the others mostly fail on its absence
            rank = min(errors, key=lambda r: errors[r].failed_at)
            exc = errors[rank].error
            if isinstance(exc, (Parta2Error, KeyboardInterrupt)):
                exc.add_note(f"in training process {rank} of {nprocs}:\n{errors[rank].trace}")
                raise exc
            raise Parta2Error(f"training process {rank} of {nprocs} failed:\n"
                              f"{errors[rank].trace}")
        if failure is not None or 0 not in outcomes or outcomes[0].result is None:
            raise Parta2Error("training processes failed without a message: "
                              f"{failure or 'rank 0 left no result'}")
        return outcomes[0].result
