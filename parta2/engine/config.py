"""The run configuration: ``data`` + ``model`` + ``train`` sections, YAML in and out.

A run config file (``configs/*.yaml``) has exactly these top-level keys::

    description: "free text"          # optional
    data:  {...}                      # parta2.data.config.DataConfig
    model: {...}                      # parta2.model.config.ModelConfig
    train: {...}                      # TrainConfig below

:func:`load_config` reads one, applies ``--set section.key=value`` overrides
and validates the lot: an unknown key anywhere is a
:class:`~parta2.errors.ConfigError` naming the dotted key (``train.lrr``),
never silently ignored. :func:`save_config` writes the resolved config (every
default filled in) — what ``parta2 train`` stores as ``RUN/config.yaml`` and
inside every checkpoint.

Defaults of :class:`TrainConfig` are the paper's (Adam, lr 0.001, cosine
annealing, batch 6, 50 epochs); OpenPCDet's recipe is
``schedule: onecycle, optimizer: adamw, lr: 0.01, epochs: 80``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from parta2.config import apply_overrides, from_dict, load_yaml, save_yaml, to_dict
from parta2.data.config import DataConfig
from parta2.model.config import ModelConfig

__all__ = [
    "TrainConfig", "Config", "load_config", "save_config", "config_from_dict", "config_to_dict",
]


@dataclass
class TrainConfig:
    """The ``train:`` section: optimisation, schedule, logging, checkpoints.

    Attributes:
        optimizer: ``adam`` (L2 weight decay added to the gradient, as
            ``torch.optim.Adam``) or ``adamw`` (decoupled decay; what
            OpenPCDet's ``adam_onecycle`` does).
        lr: peak learning rate (paper 0.001; OpenPCDet one-cycle 0.01).
        weight_decay: paper silent; OpenPCDet 0.01, decoupled (``adamw`` here).
        betas: Adam (beta1, beta2); OpenPCDet (0.9, 0.99). With ``onecycle``
            beta1 cycles between ``onecycle_moms`` instead.
        schedule: ``cosine`` (paper: cosine annealing from ``lr`` to
            ``lr * min_lr_ratio``, stepped every iteration), ``onecycle``
            (OpenPCDet: ``torch.optim.lr_scheduler.OneCycleLR``, cosine
            phases, momentum cycling) or ``constant``.
        warmup_steps: linear warm-up iterations of the ``cosine`` schedule
            (from ``lr * warmup_ratio``); 0 = none (paper).
        warmup_ratio: start factor of the warm-up.
        min_lr_ratio: final lr of ``cosine`` as a fraction of ``lr``.
        onecycle_pct_start / onecycle_div_factor / onecycle_final_div_factor /
            onecycle_moms: OpenPCDet's 0.4, 10, 1e4 and (0.95, 0.85).
        epochs: passes over the training split (paper 50).
        batch_size: frames per process per step (OpenPCDet's
            ``BATCH_SIZE_PER_GPU``); the global batch is this times the
            number of processes.
        grad_clip: max global L2 norm of the gradient (OpenPCDet 10); 0 = off.
        num_workers: DataLoader worker processes (0 = load in the main one).
        eval_every: evaluate on ``eval_split`` every this many epochs (and
            after the last one); 0 = only after the last one.
        eval_split: the split evaluated during training (``ImageSets/<split>.txt``);
            "" = never evaluate during training.
        best_metric: key of the flattened evaluation metrics that picks
            ``best.pt`` (higher is better), e.g. ``Car/AP_R40/3d/moderate``;
            "" = the first class's 3D AP (R40, moderate).
        seed: seed of model initialisation, data order and dropout.
        deterministic: ``torch.use_deterministic_algorithms(True)`` (CUDA
            needs ``CUBLAS_WORKSPACE_CONFIG``; slower).
        amp: on CUDA, mixed precision (``torch.autocast`` float16 + a
            ``GradScaler``); ignored on CPU.
        cpu_bf16: on CPU, ``torch.autocast("cpu", bfloat16)``; off by default
            (see benchmarks/RESULTS.md for whether it helps).
        adaptive_threads: on CPU, run each step on the intra-op threads the other
            processes (dataloader workers included) leave free
            (:class:`parta2.engine.threads.ThreadGovernor`; ``PARTA2_ADAPTIVE_THREADS=0``
            switches it off everywhere). Off: every step on the threads the run started
            with, which a run that must repeat bitwise needs (torch's dense convolutions
            round differently on another thread count).
        sync_bn: with several CUDA processes, convert BatchNorm layers to
            ``torch.nn.SyncBatchNorm`` (torch supports it on CUDA only; ignored on
            CPU with a note in log.txt).
        precise_bn_batches: before each evaluation and at the end of training,
            re-estimate every BatchNorm layer's running statistics as the average over
            this many fixed training batches (``parta2.engine.precise_bn``; the moving
            averages of short small-batch runs are far off); 0 = keep the moving averages.
        find_unused_parameters: DistributedDataParallel's flag; needed when
            some parameters get no gradient in a step.
        dist_timeout_min: collective-operation timeout with several processes
            (rank 0 evaluates while the others wait).
        max_nonfinite_steps: abort after this many consecutive steps with a
            non-finite loss or gradient (each one is skipped with a warning).
        divergence_factor: stop with ``TrainingError`` ("training diverged") at the
            first step whose loss, or gradient norm before clipping, exceeds this
            many times its running value (a geometric moving average of the
            accepted steps; during a warm-up of 3 steps only ``factor ** 2``
            counts); nothing is saved at that step, so ``last.pt`` / ``best.pt``
            stay the last checkpoints written before it. 0 = off.
        log_every: write a ``metrics.jsonl`` line and refresh the bar's loss
            terms every this many steps.
        checkpoint_every: also write ``last.pt`` every this many steps
            (0 = only at the end of each epoch and on interrupt).
        plot: redraw ``loss.png`` / ``ap.png`` after each epoch.
    """

    optimizer: Literal["adam", "adamw"] = "adam"
    lr: float = 0.001
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.99)
    schedule: Literal["cosine", "onecycle", "constant"] = "cosine"
    warmup_steps: int = 0
    warmup_ratio: float = 0.1
    min_lr_ratio: float = 0.0
    onecycle_pct_start: float = 0.4
    onecycle_div_factor: float = 10.0
    onecycle_final_div_factor: float = 1e4
    onecycle_moms: tuple[float, float] = (0.95, 0.85)
    epochs: int = 50
    batch_size: int = 6
    grad_clip: float = 10.0
    num_workers: int = 2
    eval_every: int = 5
    eval_split: str = "val"
    best_metric: str = ""
    seed: int = 0
    deterministic: bool = False
    amp: bool = True
    cpu_bf16: bool = False
    adaptive_threads: bool = True
    sync_bn: bool = False
    precise_bn_batches: int = 24
    find_unused_parameters: bool = False
    dist_timeout_min: float = 60.0
    max_nonfinite_steps: int = 5
    divergence_factor: float = 1000.0
    log_every: int = 10
    checkpoint_every: int = 0
    plot: bool = True

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.precise_bn_batches < 0:
            raise ValueError(f"precise_bn_batches must be >= 0, got {self.precise_bn_batches}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        if self.num_workers < 0 or self.eval_every < 0 or self.warmup_steps < 0:
            raise ValueError("num_workers, eval_every and warmup_steps must be >= 0")
        if self.max_nonfinite_steps < 1 or self.log_every < 1 or self.checkpoint_every < 0:
            raise ValueError("max_nonfinite_steps, log_every must be >= 1, checkpoint_every >= 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0 or not 0.0 < self.warmup_ratio <= 1.0:
            raise ValueError("min_lr_ratio must be in [0, 1] and warmup_ratio in (0, 1]")
        if not 0.0 < self.onecycle_pct_start < 1.0:
            raise ValueError("onecycle_pct_start must be in (0, 1)")
        if self.divergence_factor != 0 and not self.divergence_factor > 1:
            raise ValueError("divergence_factor must be > 1 (0 = off), got "
                             f"{self.divergence_factor}")
        if self.grad_clip < 0:
            raise ValueError(f"grad_clip must be >= 0 (0 = off), got {self.grad_clip}")


@dataclass
class Config:
    """A whole run config: the three sections plus a free-text description."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    description: str = ""

    @property
    def class_names(self) -> list[str]:
        """The target classes (``data.classes``); label k is ``class_names[k - 1]``."""
        return list(self.data.classes)


def config_from_dict(data: dict | None, overrides: list[str] | None = None) -> Config:
    """Plain data (e.g. a checkpoint's ``config``) + overrides -> validated :class:`Config`."""
    return from_dict(Config, apply_overrides(data or {}, list(overrides or [])))


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> Config:
    """Read a YAML run config, apply ``key=value`` overrides, validate.

    Args:
        path: the YAML file, or None for the all-defaults config.
        overrides: ``["train.lr=0.003", "data.classes=[Car]"]``; values are YAML.

    Raises:
        ConfigError: missing/invalid file, unknown key (named with its dotted
            path), wrong value type or an out-of-range value.
    """
    data = load_yaml(path) if path is not None else {}
    return config_from_dict(data, overrides)


def save_config(cfg: Config, path: str | Path) -> None:
    """Write ``cfg`` (every key, defaults included) as YAML; :func:`load_config` reads it back."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_yaml(cfg, path)


def config_to_dict(cfg: Config) -> dict:
    """``cfg`` as plain YAML-safe data (what checkpoints store)."""
    return to_dict(cfg)
