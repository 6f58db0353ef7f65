"""Several training processes: ``torchrun --nproc_per_node N -m parta2 train ...``.

torchrun sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``; :func:`setup` reads them and initialises the default process
group (``nccl`` when training on CUDA, ``gloo`` on CPU). A process group the
caller already initialised (tests spawn processes with a ``file://`` init) is
used as it is. With one process every helper here is a no-op.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "setup", "pick_device", "all_reduce_max", "all_reduce_mean",
           "all_gather_objects", "barrier"]


@dataclass(frozen=True)
class DistInfo:
    """This process's place: ``world_size`` processes, this one is ``rank``."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    owns_group: bool = False  # True when setup() initialised the group (and should destroy it)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shutdown(self) -> None:
        """Destroy the process group if :func:`setup` created it."""
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def pick_device(requested: str | None, local_rank: int = 0) -> torch.device:
    """``--device`` or cuda (``cuda:LOCAL_RANK`` with several processes) if available, else cpu."""
    if requested:
        dev = torch.device(requested)
        if dev.type == "cuda" and not torch.cuda.is_available():
            from parta2.errors import Parta2Error

            raise Parta2Error(f"--device {requested}: CUDA is not available on this machine")
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", local_rank)
        return dev
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
    return torch.device("cpu")


def setup(device_request: str | None, timeout_min: float = 60.0) -> tuple[DistInfo, torch.device]:
    """Join (or create from torchrun's environment) the process group; pick the device."""
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
        local = int(os.environ.get("LOCAL_RANK", rank))
        info = DistInfo(world, rank, local, owns_group=False)
    else:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        info = DistInfo(world, rank, local, owns_group=False)
    device = pick_device(device_request, info.local_rank)
    if info.world_size > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(
            backend=backend, timeout=datetime.timedelta(minutes=timeout_min),
            device_id=device if device.type == "cuda" else None,
        )
        info = DistInfo(info.world_size, info.rank, info.local_rank, owns_group=True)
    elif device.type == "cuda":
        torch.cuda.set_device(device)
    return info, device


def all_reduce_max(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Element-wise max over processes (identity with one process)."""
    if info.enabled:
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
    return values


def all_reduce_mean(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Element-wise mean over processes (identity with one process)."""
    if info.enabled:
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= info.world_size
    return values


def all_gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """Every process's ``obj``, indexed by rank (``[obj]`` with one process)."""
    if not info.enabled:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()
