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
is raised again here, as it was; any other failure of a child becomes a ``Parta2Error``
that names the rank and carries its traceback text. Ctrl-C reaches every child (the
terminal signals the whole process group); each stops after the current step as
``parta2 train`` does (the stop is agreed over processes, rank 0 writes ``last.pt``), and
this process waits for them instead of dying first.
"""

from __future__ import annotations

import datetime
import os
import pickle
import signal
import tempfile
import time
import traceback
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from parta2.engine.build import Components
from parta2.engine.config import Config
from parta2.engine.train import TrainResult, train
from parta2.errors import Parta2Error

__all__ = ["usable_cores", "train_processes"]


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` elsewhere)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _worker(rank: int, nprocs: int, threads: int, folder: str, cfg: Config, data_root: str,
            run_dir: str, components: Components | None, progress: bool,
            max_steps: int | None) -> None:
    """One training process: join the group, train, leave rank 0's result (or this rank's
    error) in ``folder`` as a pickle."""
    torch.set_num_threads(threads)
    os.environ["LOCAL_RANK"] = str(rank)
    outcome: tuple[str, object]
    dist.init_process_group(
        "gloo", init_method=f"file://{Path(folder) / 'rendezvous'}", rank=rank,
        world_size=nprocs, timeout=datetime.timedelta(minutes=cfg.train.dist_timeout_min))
    try:
        result = train(cfg, data_root, run_dir, device="cpu", components=components,
                       max_steps=max_steps, progress=progress and rank == 0)
        outcome = ("result", result)
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, then re-raised
        try:
            pickle.dumps(exc)
            outcome = ("error", exc)
        except Exception:  # an exception that does not pickle: its text
            outcome = ("error", Parta2Error(f"training process {rank} failed: {exc!r}"))
        outcome = (*outcome, traceback.format_exc(), time.time())
        raise
    finally:
        if rank == 0 or outcome[0] == "error":
            with open(Path(folder) / f"rank{rank}.pkl", "wb") as f:
                pickle.dump(outcome, f)
        if dist.is_initialized():
            dist.destroy_process_group()


def _wait_for_children(signum, frame) -> None:
    """This process's SIGINT handler while its children train (a Python handler, not
    ``SIG_IGN``, which spawned children would inherit)."""


def _read_outcomes(folder: Path, nprocs: int) -> dict[int, tuple]:
    out = {}
    for rank in range(nprocs):
        path = folder / f"rank{rank}.pkl"
        if path.is_file():
            with open(path, "rb") as f:
                out[rank] = pickle.load(f)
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
        # the children get Ctrl-C from the terminal and stop after their step; this process
        # only waits for them (a child's KeyboardInterrupt, after a second Ctrl-C, comes back
        # through its outcome)
        old = signal.signal(signal.SIGINT, _wait_for_children)
        try:
            context = mp.start_processes(_worker, args=args, nprocs=nprocs, join=False,
                                         start_method="spawn")
            failure: Exception | None = None
            try:
                while not context.join():
                    pass
            except Exception as exc:  # ProcessRaisedException / ProcessExitedException
                failure = exc
        finally:
            signal.signal(signal.SIGINT, old)
        outcomes = _read_outcomes(folder, nprocs)
        errors = {r: o for r, o in outcomes.items() if o[0] == "error"}
        if errors:
            # the first rank to fail is the cause; the others mostly fail on its absence
            rank = min(errors, key=lambda r: errors[r][3])
            exc = errors[rank][1]
            if isinstance(exc, (Parta2Error, KeyboardInterrupt)):
                raise exc
            raise Parta2Error(f"training process {rank} of {nprocs} failed:\n{errors[rank][2]}")
        if failure is not None or 0 not in outcomes:
            raise Parta2Error(f"training processes failed: {failure}")
        return outcomes[0][1]
