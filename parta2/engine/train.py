"""The training loop: ``parta2 train`` (and ``torchrun ... -m parta2 train``).

One step: collate -> forward (``structures.Losses``) -> finite check (agreed
over processes) -> backward -> gradient clipping -> optimiser step ->
scheduler step (per iteration). The run folder gets ``config.yaml``,
``checkpoints/{last,best}.pt`` (``last.pt`` full and resumable, ``best.pt``
weights only: see ``engine.checkpoint``), ``log.txt``, ``metrics.jsonl`` and
``loss.png`` / ``ap.png`` (see ``engine.runlog``).

Exact resume. A checkpoint is written at a step boundary and holds the model,
optimiser, scheduler, AMP scaler, ``(epoch, batch_in_epoch, step)`` and every
process's RNG states. Nothing else carries state between steps: the data
order is a function of ``(seed, epoch)`` (``engine.sampler.SeededSampler``),
augmentation and the voxel subset functions of ``(data.seed, epoch, sample)``
(``parta2.data.dataset.KittiDataset.set_epoch`` / ``FrameCollator``), the loader iterators are
created inside a forked RNG (so the worker seeds they draw never move the global torch
RNG, which is the dropout stream), a resumed epoch skips the consumed samples in the
sampler, and evaluation runs inside a forked RNG. So on CPU a run stopped at
any step and resumed ends bit-identical to an uninterrupted one (tested).

Stopping: Ctrl-C (SIGINT) or SIGTERM asks the loop to stop after the current
step; it writes ``last.pt`` and returns, so ``--resume`` loses nothing; a
second Ctrl-C aborts at once. A hard kill loses the steps since the last
checkpoint (``train.checkpoint_every``), never the checkpoint itself (atomic
writes); the temporary an interrupted write leaves is removed at the next start.

The run folder. Everything is checked before anything is written into it: the
config builds a model (a ``ValueError`` of the model build is a ``ConfigError``),
the data split loads, and with ``--resume`` the checkpoint is read and loaded
into the model, optimiser and scheduler. Then rank 0 takes the folder's lock
(``RUN/.lock``, ``engine.runlog.RunLock``: a second writer is refused naming the
holder's pid, a stale lock is replaced with a note), removes stale temporaries,
and only then writes ``config.yaml`` and the logs. The lock is released when
:func:`train` returns or raises.

Skipped and diverging steps. A step whose loss or gradient is not finite (agreed
over processes) is skipped: no update, and the BatchNorm running statistics the
forward moved are put back bit-identical. A step whose loss, or gradient norm
before clipping, exceeds ``train.divergence_factor`` times its running value
(its square during the first 3 steps) stops the run with
``TrainingError("training diverged at step N ...")``, that step not applied and
nothing saved: ``last.pt`` and ``best.pt`` stay the last checkpoints written
before it (named in the message, with their step). The loss of step N measures
the update of step N - 1, so that ``last.pt`` may already hold diverging weights:
a fresh run with a lower ``train.lr`` is the safe way on.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from parta2.engine import distributed as D
from parta2.engine.build import Components, default_components
from parta2.engine.checkpoint import (
    capture_rng_state,
    check_resumable,
    load_checkpoint,
    load_model_state,
    restore_rng_state,
    save_checkpoint,
    save_weights,
    unwrap_model,
)
from parta2.engine.config import Config, TrainConfig, config_to_dict, save_config
from parta2.engine.evaluate import (
    check_metric_name,
    evaluate_model,
    flatten_metrics,
    select_metric,
)
from parta2.engine.precise_bn import bn_layers, update_bn_stats
from parta2.engine.runlog import RunLock, RunLog, clean_stale_temporaries, format_bytes
from parta2.engine.sampler import SeededSampler, derive_seed
from parta2.engine.threads import ThreadGovernor
from parta2.errors import CheckpointError, ConfigError, Parta2Error
from parta2.machine import apply_malloc_policy
from parta2.sparse import upgrade_optimizer_state

__all__ = [
    "TrainResult",
    "TrainingError",
    "build_optimizer",
    "build_scheduler",
    "seed_everything",
    "train",
]


class TrainingError(Parta2Error):
    """Training cannot go on (too many non-finite losses in a row, or diverged)."""


DIVERGENCE_WARMUP_STEPS = 3
"""Accepted steps a quantity needs before its divergence check starts."""
DIVERGENCE_EMA = 0.1
"""Weight of a new step in the running (geometric) value of the divergence check."""


class DivergenceMonitor:
    """Running values of the loss and gradient norm; flags a step that exceeds ``factor``
    times them.

    The running value of a quantity is the exponential moving average of its
    log (weight :data:`DIVERGENCE_EMA`), i.e. a geometric mean of the recent
    accepted steps: a spike moves it by a tenth of its size in log space, so an
    explosion that started during the warm-up is still caught a few steps on.
    During the warm-up (the first ``warmup`` accepted steps, when the running value
    rests on one or two steps) only a jump of ``factor ** 2`` is flagged.
    Only accepted (applied, finite, non-flagged) steps update it. ``factor`` 0 =
    never flags. The state is plain data (kept in the checkpoint's ``progress``).
    """

    def __init__(self, factor: float, warmup: int = DIVERGENCE_WARMUP_STEPS,
                 alpha: float = DIVERGENCE_EMA) -> None:
        self.factor, self.warmup, self.alpha = float(factor), int(warmup), float(alpha)
        self.state: dict[str, list[float]] = {}  # name -> [ema of log, count]

    def reference(self, name: str) -> float | None:
        """The running value of ``name`` (None before its first accepted step)."""
        entry = self.state.get(name)
        return math.exp(entry[0]) if entry else None

    def exceeds(self, name: str, value: float) -> float | None:
        """The running value if ``value`` diverges from it, else None (during the warm-up
        only a jump of ``factor ** 2`` counts)."""
        entry = self.state.get(name)
        if self.factor <= 0 or entry is None or not math.isfinite(value) or value <= 0:
            return None
        ref = math.exp(entry[0])
        factor = self.factor if entry[1] >= self.warmup else self.factor ** 2
        return ref if value > factor * ref else None

    def update(self, name: str, value: float) -> None:
        if not math.isfinite(value) or value <= 0:
            return
        entry = self.state.get(name)
        if entry is None:
            self.state[name] = [math.log(value), 1]
        else:
            entry[0] = (1.0 - self.alpha) * entry[0] + self.alpha * math.log(value)
            entry[1] += 1


# --------------------------------------------------------------------------- optimisation


def build_optimizer(model: nn.Module, tcfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam (L2 decay) or AdamW (decoupled decay) over the trainable parameters."""
    params = [p for p in model.parameters() if p.requires_grad]
    cls = torch.optim.AdamW if tcfg.optimizer == "adamw" else torch.optim.Adam
    kwargs = dict(lr=tcfg.lr, betas=tuple(tcfg.betas), weight_decay=tcfg.weight_decay)
    # The fused kernel (torch >= 2.4 on CPU) is ~4x faster than the default foreach one on
    # this detector's 50M parameters (0.14 -> 0.035 s per step, 2 CPU threads).
    try:
        return cls(params, fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):  # older torch, or a device without it
        return cls(params, **kwargs)


def _cosine_factor(step: int, total: int, tcfg: TrainConfig) -> float:
    """lr multiplier of the ``cosine`` schedule at iteration ``step`` (0-based)."""
    if step < tcfg.warmup_steps:
        return tcfg.warmup_ratio + (1.0 - tcfg.warmup_ratio) * step / tcfg.warmup_steps
    span = max(total - tcfg.warmup_steps, 1)
    t = min(step - tcfg.warmup_steps, span) / span
    return tcfg.min_lr_ratio + (1.0 - tcfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def build_scheduler(optimizer: torch.optim.Optimizer, tcfg: TrainConfig, total_steps: int):
    """The per-iteration lr schedule over ``total_steps`` iterations."""
    total_steps = max(int(total_steps), 1)
    if tcfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=tcfg.lr, total_steps=total_steps,
            pct_start=tcfg.onecycle_pct_start, anneal_strategy="cos",
            div_factor=tcfg.onecycle_div_factor, final_div_factor=tcfg.onecycle_final_div_factor,
            cycle_momentum=True, max_momentum=tcfg.onecycle_moms[0],
            base_momentum=tcfg.onecycle_moms[1],
        )
    if tcfg.schedule == "cosine":
        return torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: _cosine_factor(step, total_steps, tcfg)
        )
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy's global RNG and torch (CPU and CUDA)."""
    import random

    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


# --------------------------------------------------------------------------- stop requests


class _StopFlag:
    """SIGINT/SIGTERM -> stop after the current step; a second SIGINT aborts."""

    def __init__(self) -> None:
        self.requested = False
        self._old: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        tqdm.write("parta2 train: stopping after this step (writes last.pt; Ctrl-C again aborts)")

    @contextmanager
    def installed(self):
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        try:
            yield self
        finally:
            for sig, old in self._old.items():
                signal.signal(sig, old)


# --------------------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    """What :func:`train` did.

    Attributes:
        run_dir / last_checkpoint / best_checkpoint: paths (best None if never evaluated).
        epoch: epochs completed; step: optimiser steps taken in total (skipped ones included).
        finished: all epochs done (False: stopped by ``max_steps`` or a signal).
        metrics: the last evaluation's flat metrics ({} if none).
        rank: this process's rank (0 alone, or the main process of several).
    """

    run_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    epoch: int
    step: int
    finished: bool
    metrics: dict = field(default_factory=dict)
    rank: int = 0


def _config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain config trees."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _config_diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} -> {b!r}"]


class _Trainer:
    """State of one training run (one per process)."""

    def __init__(self, cfg: Config, data_root: Path, run_dir: Path, components: Components,
                 device: str | None, progress: bool) -> None:
        self.cfg, self.tcfg = cfg, cfg.train
        self.data_root, self.run_dir = Path(data_root), Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.components = components
        self.dist, self.device = D.setup(device, cfg.train.dist_timeout_min)
        self.log = RunLog(self.run_dir, enabled=self.dist.is_main, echo=progress, deferred=True)
        self.show_bar = progress and self.dist.is_main
        self.stop = _StopFlag()
        self.best_value: float | None = None
        self.metrics: dict = {}
        self.lock: RunLock | None = None
        self.saved_step: int | None = None  # step of the last.pt this run wrote or resumed
        self.monitor = DivergenceMonitor(cfg.train.divergence_factor)
        self.diverged: tuple[str, float, float | None] | None = None

    # ---------------------------------------------------------------- building

    def build(self) -> None:
        cfg, tcfg = self.cfg, self.tcfg
        check_metric_name(tcfg.best_metric, cfg.class_names)
        if tcfg.deterministic:
            torch.use_deterministic_algorithms(True)
        seed_everything(tcfg.seed)  # identical initial weights on every rank
        try:
            model = self.components.build_model(cfg)
        except ConfigError:
            raise
        except ValueError as exc:  # the model's own checks of its config
            raise ConfigError(f"the model cannot be built from this config: {exc}") from exc
        model = model.to(self.device)
        if self.dist.enabled and tcfg.sync_bn:
            if self.device.type == "cuda":
                model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
            else:
                self.log.info("train.sync_bn ignored: torch's SyncBatchNorm needs CUDA; on CPU "
                              "each process normalises with its own batch statistics")
        self.model = model
        self.optimizer = build_optimizer(model, tcfg)
        self.train_set = self.components.build_dataset(cfg, self.data_root, "train", True)
        if len(self.train_set) == 0:
            raise Parta2Error(f"{self.data_root}: the train split is empty")
        self.sampler = SeededSampler(
            len(self.train_set), seed=tcfg.seed, shuffle=True,
            num_replicas=self.dist.world_size, rank=self.dist.rank,
        )
        self.loader = self.components.make_loader(
            self.train_set, cfg, tcfg.batch_size, tcfg.num_workers, self.sampler)
        self.steps_per_epoch = math.ceil(self.sampler.per_rank / tcfg.batch_size)
        self.total_steps = tcfg.epochs * self.steps_per_epoch
        self.scheduler = build_scheduler(self.optimizer, tcfg, self.total_steps)
        self.use_amp = tcfg.amp and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda") if self.use_amp else None
        if self.dist.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = nn.parallel.DistributedDataParallel(
                model, device_ids=ids, find_unused_parameters=tcfg.find_unused_parameters
            )
        else:
            self.ddp = model
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.bn_buffers = [b for m in bn_layers(model) for b in m.buffers(recurse=False)]

    def _bn_snapshot(self) -> list[torch.Tensor]:
        """Copies of every BatchNorm buffer (running mean/var, batch count)."""
        return [b.detach().clone() for b in self.bn_buffers]

    def _bn_restore(self, snapshot: list[torch.Tensor]) -> None:
        """Put the BatchNorm buffers back (a skipped step leaves no trace)."""
        with torch.no_grad():
            for b, saved in zip(self.bn_buffers, snapshot):
                b.copy_(saved)

    def _autocast(self):
        if self.use_amp:
            return torch.autocast("cuda", dtype=torch.float16)
        if self.tcfg.cpu_bf16 and self.device.type == "cpu":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return nullcontext()

    # ---------------------------------------------------------------- checkpoints

    def _progress(self, epoch: int, batch_in_epoch: int, step: int) -> dict:
        return {"epoch": epoch, "batch_in_epoch": batch_in_epoch, "step": step,
                "best_value": self.best_value, "world_size": self.dist.world_size,
                "steps_per_epoch": self.steps_per_epoch, "divergence": self.monitor.state}

    def save(self, epoch: int, batch_in_epoch: int, step: int) -> Path:
        """Write last.pt, the full checkpoint (collective: every rank's RNG state is gathered)."""
        rng = D.all_gather_objects(capture_rng_state(), self.dist)
        path = self.ckpt_dir / "last.pt"
        if self.dist.is_main:
            save_checkpoint(
                path, model=self.model, config=config_to_dict(self.cfg),
                class_names=self.cfg.class_names, optimizer=self.optimizer,
                scheduler=self.scheduler, scaler=self.scaler,
                progress=self._progress(epoch, batch_in_epoch, step),
                rng=rng, metrics=self.metrics,
            )
        self.saved_step = step
        return path

    def save_best(self, epoch: int, step: int) -> Path:
        """Write best.pt: weights only (the model last.pt holds now, no training state)."""
        path = self.ckpt_dir / "best.pt"
        save_weights(path, model=self.model, config=config_to_dict(self.cfg),
                     class_names=self.cfg.class_names,
                     progress=self._progress(epoch, 0, step), metrics=self.metrics)
        return path

    def restore(self) -> tuple[int, int, int]:
        """Load last.pt into the model, optimiser, scheduler and RNGs (nothing is written:
        the run folder is touched only once this succeeded); returns ``(epoch,
        batch_in_epoch, step)`` to continue from."""
        path = self.ckpt_dir / "last.pt"
        if not path.is_file():
            raise CheckpointError(f"--resume: nothing to resume, {path} does not exist")
        self.resumed_stat = _file_stamp(path)
        ckpt = load_checkpoint(path)  # CPU: RNG states must stay CPU tensors; load_state_dict moves the rest
        check_resumable(ckpt, path)
        diff = _config_diff(ckpt["config"], config_to_dict(self.cfg))
        if diff:
            self.log.info("resuming with a changed config (the run will differ from an "
                          "uninterrupted one): " + "; ".join(diff[:8]))
        load_model_state(self.model, ckpt, source=path)
        try:
            self.optimizer.load_state_dict(
                upgrade_optimizer_state(unwrap_model(self.model), self.optimizer, ckpt["optimizer"]))
            self.scheduler.load_state_dict(ckpt["scheduler"])
            if self.scaler is not None and ckpt.get("scaler"):
                self.scaler.load_state_dict(ckpt["scaler"])
        except (KeyError, ValueError, TypeError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: cannot restore the optimiser/scheduler: {exc}") from exc
        if isinstance(self.scheduler, torch.optim.lr_scheduler.OneCycleLR):
            self.scheduler.total_steps = self.total_steps
        prog = ckpt.get("progress") or {}
        self.best_value = prog.get("best_value")
        self.monitor.state = {k: [float(v[0]), int(v[1])]
                              for k, v in (prog.get("divergence") or {}).items()}
        self.metrics = dict(ckpt.get("metrics") or {})
        rng = ckpt.get("rng") or []
        if len(rng) == self.dist.world_size:
            restore_rng_state(rng[self.dist.rank])
        else:
            self.log.info(f"checkpoint was written by {len(rng)} process(es), this run has "
                          f"{self.dist.world_size}: RNG streams are re-seeded")
            seed_everything(derive_seed(self.tcfg.seed, prog.get("step", 0), self.dist.rank))
        epoch, batch, step = int(prog["epoch"]), int(prog["batch_in_epoch"]), int(prog["step"])
        if prog.get("steps_per_epoch", self.steps_per_epoch) != self.steps_per_epoch:
            self.log.info("the number of steps per epoch changed since the checkpoint: "
                          "continuing at the start of its next epoch")
            epoch, batch = (epoch + 1, 0) if batch else (epoch, 0)
        self.saved_step = int(prog["step"])
        self.log.info(f"resumed from {path} at epoch {epoch + 1}, batch {batch}, step {step}")
        return epoch, batch, step

    def _take_folder(self, resume: bool) -> None:
        """Rank 0, once everything is validated: lock the run folder, re-check it under the
        lock, remove stale temporaries, write config.yaml and open the logs."""
        self.lock = RunLock(self.run_dir)
        note = self.lock.acquire()
        if note:
            self.log.info(note)
        if not resume and (self.ckpt_dir / "last.pt").exists():
            raise Parta2Error(f"{self.run_dir} already holds a run; pass --resume to continue "
                              "it or choose another --out")
        files, size = clean_stale_temporaries(self.run_dir, older_than=self.lock.acquired_at)
        if files:
            self.log.info(f"removed {files} stale temporary file(s) of an interrupted write "
                          f"({format_bytes(size)}) from {self.run_dir}")
        save_config(self.cfg, self.run_dir / "config.yaml")
        self.log.open()

    def release(self) -> None:
        """Drop the run folder's lock (rank 0; idempotent)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _checkpoint_note(self) -> str:
        """Which checkpoints exist (the truth, for an abort message)."""
        last, best = self.ckpt_dir / "last.pt", self.ckpt_dir / "best.pt"
        if last.is_file():
            at = f" (step {self.saved_step})" if self.saved_step is not None else ""
            note = f"the last checkpoint is {last}{at}"
        else:
            every = self.tcfg.checkpoint_every
            due = min(every, self.steps_per_epoch) if every else self.steps_per_epoch
            note = (f"no checkpoint has been written (the first was due at step {due}, "
                    f"train.checkpoint_every={self.tcfg.checkpoint_every})")
        if best.is_file():
            note += f"; best: {best}"
        return note

    # ---------------------------------------------------------------- evaluation

    def evaluate(self, epoch: int, step: int) -> None:
        """Evaluate on the val split (rank 0; others wait) without touching training RNG."""
        split = self.tcfg.eval_split
        if not split:
            return
        if self.dist.is_main:
            rng = capture_rng_state()  # evaluation must not move the training streams
            dataset = self.components.build_dataset(self.cfg, self.data_root, split, False)
            result = evaluate_model(
                unwrap_model(self.model), self.cfg, dataset,
                out_dir=self.run_dir / "eval" / f"epoch_{epoch + 1:03d}",
                device=self.device, make_loader=self.components.make_loader,
                batch_size=self.tcfg.batch_size, num_workers=self.tcfg.num_workers,
                progress=self.show_bar,
            )
            restore_rng_state(rng)
            self.model.train()
            self.metrics = flatten_metrics(result)
            self.log.record({"kind": "eval", "epoch": epoch, "step": step, "metrics": self.metrics})
            key, value = select_metric(self.metrics, self.tcfg.best_metric, self.cfg.class_names)
            self.log.info(f"epoch {epoch + 1}: {key} = "
                          + (f"{value:.2f}" if value is not None else "n/a"))
            self.is_best = value is not None and math.isfinite(value) and (
                self.best_value is None or value > self.best_value)
            if self.is_best:
                self.best_value = value
        D.barrier(self.dist)

    def precise_bn(self, epoch: int) -> None:
        """Re-estimate the BN running statistics (``parta2.engine.precise_bn``) over
        ``train.precise_bn_batches`` fixed training batches of this epoch, without touching
        the training RNG streams; every process takes part (statistics averaged)."""
        tcfg = self.tcfg
        if tcfg.precise_bn_batches <= 0 or not bn_layers(self.model):
            return
        rng = capture_rng_state()
        world, rank = self.dist.world_size, self.dist.rank
        want = tcfg.precise_bn_batches * tcfg.batch_size * world
        order = torch.randperm(len(self.train_set), generator=torch.Generator().manual_seed(
            derive_seed(tcfg.seed, 2, epoch)))
        idx = order.repeat(math.ceil(want / len(order)))[:want][rank::world].tolist()
        loader = self.components.make_loader(self.train_set, self.cfg, tcfg.batch_size,
                                             tcfg.num_workers, idx)  # a list is a sampler

        def forward(batch):
            with self._autocast():
                self.model(batch.to(self.device))

        n = update_bn_stats(self.model, loader, forward,
                            reduce=(lambda t: D.all_reduce_mean(t, self.dist))
                            if self.dist.enabled else None)
        restore_rng_state(rng)
        self.log.info(f"epoch {epoch + 1}: BN statistics re-estimated over {n} batches "
                      f"({len(idx)} training frames per process)")

    # ---------------------------------------------------------------- loop

    def _epoch_batches(self, epoch: int, start_batch: int):
        """An iterator over the batches of ``epoch`` from ``start_batch`` on (the sampler
        skips the consumed samples).

        Creating a DataLoader iterator draws its workers' base seed from the global torch
        RNG unless the loader has its own generator; the global RNG is the model's stream
        (dropout, RoI sampling) and a resumed run creates its iterator at another point
        of that stream, so the iterator is made inside a forked RNG.
        """
        if hasattr(self.train_set, "set_epoch"):
            self.train_set.set_epoch(epoch)
        self.sampler.set_epoch(epoch, start=start_batch * self.tcfg.batch_size)
        with torch.random.fork_rng(devices=[]):
            return iter(self.loader)

    def step(self, batch) -> tuple[str, Any, float]:
        """One optimisation step; returns (``"ok"``, ``"skipped"`` (non-finite) or
        ``"diverged"``, the ``Losses``, gradient norm before clipping).

        A skipped or diverged step changes nothing: no update, and the BatchNorm
        buffers the train-mode forward moved are restored.
        """
        batch = batch.to(self.device)
        bn = self._bn_snapshot()
        with self._autocast():
            losses = self.ddp(batch)
        loss = losses.total
        value = float(loss.detach())
        ref = self.monitor.exceeds("loss", value)
        flags = torch.tensor([0.0 if math.isfinite(value) else 1.0, float(self.stop.requested),
                              0.0 if ref is None else 1.0], device=loss.device)
        flags = D.all_reduce_max(flags, self.dist)
        self.stop_all = bool(flags[1] > 0)
        if flags[0] > 0 or flags[2] > 0:
            self.optimizer.zero_grad(set_to_none=True)
            self._bn_restore(bn)
            if flags[0] > 0:
                return "skipped", losses, float("nan")
            self.diverged = ("loss", value, ref if ref is not None
                             else self.monitor.reference("loss"))
            return "diverged", losses, float("nan")
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.optimizer)
        else:
            loss.backward()
        max_norm = self.tcfg.grad_clip if self.tcfg.grad_clip > 0 else float("inf")
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
        finite = math.isfinite(grad_norm)
        gref = self.monitor.exceeds("grad_norm", grad_norm)  # same on every rank (DDP)
        if gref is not None:
            self.optimizer.zero_grad(set_to_none=True)
            self._bn_restore(bn)
            self.diverged = ("gradient norm", grad_norm, gref)
            return "diverged", losses, grad_norm
        if self.scaler is not None:  # the scaler skips inf/nan steps itself (and lowers its scale)
            scale = self.scaler.get_scale()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            if self.scaler.get_scale() < scale:  # it skipped this one
                self._bn_restore(bn)
            finite = True
        elif finite:
            self.optimizer.step()
        else:
            self._bn_restore(bn)
        self.optimizer.zero_grad(set_to_none=True)
        if finite:
            self.monitor.update("loss", value)
            self.monitor.update("grad_norm", grad_norm)
        return ("ok" if finite else "skipped"), losses, grad_norm

    def run(self, resume: bool, max_steps: int | None) -> TrainResult:
        tcfg = self.tcfg
        last = self.ckpt_dir / "last.pt"
        if self.dist.is_main:  # cheap checks first (repeated under the lock)
            if not resume and last.exists():
                raise Parta2Error(f"{self.run_dir} already holds a run; pass --resume to continue "
                                  "it or choose another --out")
            if resume and not last.is_file():
                raise CheckpointError(f"--resume: nothing to resume, {last} does not exist")
        # validate everything before the run folder is touched
        self.build()
        epoch, batch_in_epoch, step = 0, 0, 0
        if resume:
            epoch, batch_in_epoch, step = self.restore()
        failure: BaseException | None = None
        if self.dist.is_main:
            try:
                self._take_folder(resume)
                if resume and _file_stamp(last) != self.resumed_stat:  # replaced meanwhile
                    epoch, batch_in_epoch, step = self.restore()
                if resume:
                    self.log.truncate_after(step)
            except Exception as exc:  # re-raised below, once the other ranks know
                failure = exc
        if self.dist.enabled:  # the other ranks must not wait for a rank 0 that gave up
            failed = D.all_reduce_max(torch.tensor([float(failure is not None)],
                                                   device=self.device), self.dist)
            if failed[0] > 0 and failure is None:
                raise TrainingError("rank 0 could not take the run folder (see its message)")
        if failure is not None:
            raise failure
        if not resume:
            seed_everything(derive_seed(tcfg.seed, 1, self.dist.rank))  # dropout stream per rank
            self.log.info(f"training {type(self.model).__name__} on {self.device} x "
                          f"{self.dist.world_size}: {len(self.train_set)} frames, "
                          f"{self.steps_per_epoch} steps/epoch, {tcfg.epochs} epochs")
            fmt = getattr(self.train_set, "format", None)
            if fmt is not None:  # the dataset's layout and how its point files are read
                from parta2.data.pointcloud_io import intensity_rule

                d = self.cfg.data
                self.log.info(f"data: {fmt} layout; data.point_dims "
                              f"{d.point_dims if d.point_dims is not None else 'not set (4)'}; "
                              f"{intensity_rule(d.intensity_max)}")
        self.ddp.train()
        bar = tqdm(total=self.total_steps, initial=step, disable=not self.show_bar,
                   dynamic_ncols=True, unit="step", smoothing=0.1)
        self.nonfinite, self.stop_all, self.is_best = 0, False, False
        self.tick, self.tick_step = time.perf_counter(), step
        stopped = False
        governor = ThreadGovernor(enabled=None if tcfg.adaptive_threads
                                  and self.device.type == "cpu" else False)
        with self.stop.installed():
            while epoch < tcfg.epochs and not stopped:
                bar.set_description(f"epoch {epoch + 1}/{tcfg.epochs}")
                for batch in self._epoch_batches(epoch, batch_in_epoch):
                    with governor.applied():  # the cores the other processes leave free
                        self._train_step(batch, bar, epoch, step + 1)
                    step, batch_in_epoch = step + 1, batch_in_epoch + 1
                    stopped = self.stop_all or (max_steps is not None and step >= max_steps)
                    if batch_in_epoch >= self.steps_per_epoch:
                        break  # the epoch's end is handled below (eval + checkpoint)
                    if stopped or (tcfg.checkpoint_every and step % tcfg.checkpoint_every == 0):
                        self.save(epoch, batch_in_epoch, step)
                    if stopped:
                        break
                if batch_in_epoch >= self.steps_per_epoch:
                    self._end_epoch(epoch, step)
                    epoch, batch_in_epoch = epoch + 1, 0
        finished = epoch >= tcfg.epochs
        bar.close()
        if not finished:
            self.log.info(f"stopped at step {step} (epoch {epoch + 1}); continue with --resume")
        else:
            self.log.info(f"finished {tcfg.epochs} epochs ({step} steps)")
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.run_dir, self.ckpt_dir / "last.pt",
                           best if best.exists() else None, epoch, step, finished, self.metrics,
                           self.dist.rank)

    def _train_step(self, batch, bar, epoch: int, step: int) -> None:
        """:meth:`step` plus the scheduler, non-finite / divergence bookkeeping and logging
        (``step``: 1-based)."""
        status, losses, grad_norm = self.step(batch)
        if status == "diverged":
            what, value, ref = self.diverged
            running = f"{ref:.3g}" if ref is not None else "n/a"
            message = (f"training diverged at step {step}: {what} {value:.3g} vs running "
                       f"{running} (more than train.divergence_factor="
                       f"{self.tcfg.divergence_factor:g} times); lower train.lr (now "
                       f"{self.tcfg.lr:g}). The step was not applied and nothing was saved; "
                       f"{self._checkpoint_note()}" + (" (written before this step: it may "
                       "already hold the diverging weights)" if self.saved_step else ""))
            self.log.info(f"warning: {message}", echo=False)  # the caller prints the error
            bar.close()  # the error line goes below the bar, not onto it
            raise TrainingError(message)
        self.scheduler.step()
        bar.update(1)
        if status == "skipped":
            self.nonfinite += 1
            self.log.info(f"step {step}: non-finite loss or gradient "
                          f"({losses.as_floats()}); step skipped ({self.nonfinite} in a row)")
            if self.nonfinite >= self.tcfg.max_nonfinite_steps:
                message = (
                    f"{self.nonfinite} consecutive steps with a non-finite loss/gradient (last "
                    f"at step {step}); lower train.lr (now {self.tcfg.lr:g}) or check the data; "
                    f"{self._checkpoint_note()}")
                self.log.info(message, echo=False)
                bar.close()
                raise TrainingError(message)
            return
        self.nonfinite = 0
        if step % self.tcfg.log_every == 0 or step == self.total_steps:
            self._log_step(bar, epoch, step, losses, grad_norm)

    def _end_epoch(self, epoch: int, step: int) -> None:
        """Evaluate if due, write last.pt (at the next epoch's start) and best.pt, plot."""
        tcfg = self.tcfg
        self.is_best = False
        if epoch + 1 == tcfg.epochs or (tcfg.eval_every and (epoch + 1) % tcfg.eval_every == 0):
            self.precise_bn(epoch)
            self.evaluate(epoch, step)
        self.save(epoch + 1, 0, step)
        if self.dist.is_main:
            if self.is_best:
                self.save_best(epoch + 1, step)
            if tcfg.plot:
                self.log.plot()

    def _log_step(self, bar, epoch: int, step: int, losses, grad_norm: float) -> None:
        floats = losses.as_floats()
        names = sorted(floats)
        vals = D.all_reduce_mean(torch.tensor([floats[k] for k in names], dtype=torch.float64,
                                              device=self.device), self.dist).tolist()
        floats = dict(zip(names, vals))
        now, tick, steps = time.perf_counter(), self.tick, max(step - self.tick_step, 1)
        self.tick, self.tick_step = now, step
        lr = self.optimizer.param_groups[0]["lr"]
        if self.dist.is_main:
            bar.set_postfix({k: f"{v:.3g}" for k, v in floats.items()} | {"lr": f"{lr:.2e}"},
                            refresh=False)
            self.log.record({"kind": "train", "epoch": epoch, "step": step, "lr": lr,
                             "loss": floats, "grad_norm": grad_norm,
                             "sec_per_step": (now - tick) / steps})


def train(
    cfg: Config,
    data_root: str | Path,
    run_dir: str | Path,
    *,
    resume: bool = False,
    device: str | None = None,
    components: Components | None = None,
    max_steps: int | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or with ``resume`` continue) a run.

    Args:
        cfg: the run config.
        data_root: KITTI-layout dataset root (splits ``train`` and ``cfg.train.eval_split``).
        run_dir: the run folder (created; must not hold a run unless ``resume``).
        device: ``cpu``/``cuda``/``cuda:1``; default cuda if available.
        components: model/dataset/loader builders (default :func:`default_components`).
        max_steps: stop (with a checkpoint) once this many global steps are done.
        progress: show the tqdm bar and echo log lines.
    """
    apply_malloc_policy()  # large tensors every step: reuse freed blocks (parta2.machine)
    trainer = _Trainer(cfg, Path(data_root), Path(run_dir), components or default_components(),
                       device, progress)
    try:
        return trainer.run(resume, max_steps)
    finally:
        trainer.release()
        trainer.dist.shutdown()


def _file_stamp(path: Path) -> tuple[int, int, int] | None:
    """(inode, size, mtime) of a file (None if missing): was it replaced?"""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns
