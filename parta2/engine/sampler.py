"""The training data order as a pure function of (seed, epoch), sharded and resumable.

:class:`SeededSampler` draws epoch ``e``'s permutation from a generator
seeded with ``seed + e`` (as ``torch.utils.data.DistributedSampler`` does),
pads it to a multiple of the number of processes by wrapping around and gives
rank ``r`` the slice ``perm[r::world_size]``; ``start`` skips the samples a
resumed run already consumed this epoch. Together with the dataset's
per-sample RNG (``KittiDataset.sample_rng``: ``(data.seed, epoch, index)``)
the data pipeline carries no hidden state between steps, whatever the number
of workers — which is what exact resume needs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler

__all__ = ["SeededSampler", "derive_seed"]


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from a tuple of non-negative integers (NumPy SeedSequence hashing)."""
    state = np.random.SeedSequence([int(k) for k in keys]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


class SeededSampler(Sampler[int]):
    """Sample indices of one process for one epoch: seeded, sharded, resumable.

    Args:
        num_samples: dataset length.
        seed: base seed; epoch ``e`` uses ``torch.Generator().manual_seed(seed + e)``.
        shuffle: False -> ``0, 1, 2, ...`` (evaluation).
        num_replicas / rank: process count and this process's rank.
    """

    def __init__(
        self, num_samples: int, seed: int = 0, shuffle: bool = True,
        num_replicas: int = 1, rank: int = 0,
    ) -> None:
        if num_samples < 1:
            raise ValueError("SeededSampler needs at least one sample")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} outside [0, {num_replicas})")
        self.num_samples = num_samples
        self.seed = seed
        self.shuffle = shuffle
        self.num_replicas = num_replicas
        self.rank = rank
        self.epoch = 0
        self.start = 0

    @property
    def per_rank(self) -> int:
        """Indices each rank gets per epoch (after padding)."""
        return math.ceil(self.num_samples / self.num_replicas)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Select epoch ``epoch`` and skip its first ``start`` indices of this rank."""
        self.epoch = epoch
        self.start = start

    def epoch_indices(self) -> list[int]:
        """This rank's full index list for the current epoch (``start`` ignored)."""
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            perm = torch.randperm(self.num_samples, generator=g).tolist()
        else:
            perm = list(range(self.num_samples))
        total = self.per_rank * self.num_replicas
        while len(perm) < total:  # pad by wrapping around (DistributedSampler's rule)
            perm += perm[: total - len(perm)]
        return perm[self.rank:total:self.num_replicas]

    def __iter__(self) -> Iterator[int]:
        return iter(self.epoch_indices()[self.start:])

    def __len__(self) -> int:
        return max(self.per_rank - self.start, 0)
