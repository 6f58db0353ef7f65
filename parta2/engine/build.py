"""How a run's model, datasets and loaders are made, and a model rebuilt from a checkpoint.

The one place that names the concrete model (``parta2.model.build_model``) and data
(``KittiDataset`` and its ``make_dataloader``): training, evaluation, inference, the
ablation and the demo take a :class:`Components` (default :func:`default_components`)
or call :func:`model_from_checkpoint`, so tests can substitute stand-ins.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

from parta2.data.dataset import KittiDataset, make_dataloader
from parta2.engine.checkpoint import load_checkpoint, load_model_state
from parta2.engine.config import Config, config_from_dict
from parta2.engine.distributed import pick_device
from parta2.errors import CheckpointError, ConfigError
from parta2.model import build_model as build_parta2

__all__ = ["Components", "SkipRandomInit", "default_components", "model_from_checkpoint"]


@dataclass
class Components:
    """What a run is built from. The defaults are parta2's model and KITTI data;
    tests substitute small stand-ins honouring the same interfaces.

    Attributes:
        build_model: ``(cfg) -> nn.Module`` whose ``forward(batch)`` returns
            ``structures.Losses`` in train mode and ``list[Detections]`` in eval mode.
        build_dataset: ``(cfg, root, split, training) -> Dataset`` of
            ``structures.Frame``; ``set_epoch(epoch)`` selects the epoch's
            augmentation draws (which must depend only on (seed, epoch, index)).
        make_loader: ``(dataset, cfg, batch_size, num_workers, sampler) -> DataLoader``
            of ``structures.Batch`` (``None`` for an evaluation batch of only bad
            frames); ``sampler`` None means the dataset order.
    """

    build_model: Callable[[Config], nn.Module]
    build_dataset: Callable[[Config, Path, str, bool], Any]
    make_loader: Callable[..., Any]


def _build_model(cfg: Config) -> nn.Module:
    return build_parta2(cfg.model, cfg.class_names)


def _build_dataset(cfg: Config, root: Path, split: str, training: bool):
    return KittiDataset(root, split, cfg.class_names, cfg.data, training=training)


def _make_loader(dataset, cfg: Config, batch_size: int, num_workers: int, sampler=None):
    return make_dataloader(dataset, cfg.data, batch_size, shuffle=False, num_workers=num_workers,
                           seed=cfg.train.seed, sampler=sampler)


def default_components() -> Components:
    """parta2's model (``parta2.model.build_model``), ``KittiDataset`` and its ``make_dataloader``."""
    return Components(_build_model, _build_dataset, _make_loader)


class SkipRandomInit(TorchFunctionMode):
    """Within it, the random weight initialisers (``nn.init``'s and the in-place
    ``Tensor.uniform_`` / ``normal_`` they call) are no-ops that return their
    tensor: for a model about to receive every weight from a checkpoint (strict
    load), drawing them is wasted time — 1.6 s of a cold ``parta2 detect`` with the
    small synthetic config's 45 M-weight stage-II layer. A torch function mode is
    thread-local, so a model built at the same time in another thread is not touched.
    """

    _SKIP = frozenset({
        torch.Tensor.uniform_, torch.Tensor.normal_, nn.init.uniform_, nn.init.normal_,
        nn.init.trunc_normal_, nn.init.kaiming_uniform_, nn.init.kaiming_normal_,
        nn.init.xavier_uniform_, nn.init.xavier_normal_, nn.init.orthogonal_, nn.init.sparse_,
    })

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in self._SKIP:
            return args[0] if args else kwargs["tensor"]
        return func(*args, **(kwargs or {}))


def model_from_checkpoint(
    path: str | Path, device: str | torch.device | None = None,
    build_model: Callable[[Config], nn.Module] | None = None,
    sparse_gemm: str | None = None,
) -> tuple[nn.Module, Config]:
    """The eval-mode model of a checkpoint and its run config.

    Reads either kind of checkpoint (``engine.checkpoint``): a weights-only file
    (``best.pt``) is the smaller read; of a full one (``last.pt``) only the model
    part is read (memory-mapped) and verified, never the optimiser state. The
    model is built without drawing random initial weights: the strict state load
    sets every parameter and buffer.

    Args:
        device: default cuda if available, else cpu.
        build_model: ``(cfg) -> nn.Module`` (default ``parta2.model.build_model``).
        sparse_gemm: ``float32`` / ``bfloat16`` / ``auto``: the sparse convolutions' GEMM
            precision instead of the run config's ``model.sparse_gemm`` (``--sparse-gemm``;
            docs/sparse.md): bf16 inference of a float32-trained checkpoint.
    Raises:
        CheckpointError: unreadable checkpoint, a config this parta2 cannot read,
            or weights that do not fit the model.
    """
    ckpt = load_checkpoint(path, for_inference=True)
    try:
        cfg = config_from_dict(ckpt["config"])
    except ConfigError as exc:
        raise CheckpointError(f"{path}: the checkpoint's config is not valid here: {exc}") from exc
    if sparse_gemm is not None:
        try:
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model,
                                                                     sparse_gemm=sparse_gemm))
        except ValueError as exc:
            raise ConfigError(f"--sparse-gemm: {exc}") from exc
    if list(ckpt["class_names"]) != cfg.class_names:
        raise CheckpointError(f"{path}: class names {ckpt['class_names']} differ from the "
                              f"config's {cfg.class_names}")
    if build_model is None:
        build_model = default_components().build_model
    with SkipRandomInit():
        model = build_model(cfg)
    load_model_state(model, ckpt, source=path)
    del ckpt  # the state is copied into the model: release the file mapping
    device = pick_device(str(device) if device is not None else None)
    return model.to(device).eval(), cfg
