"""``SparseTensor``: active sites of a batched 3D voxel grid and their features.

Shapes: N active sites, C channels, B batch size, (D, H, W) the grid (z, y, x).

The layout is spconv's ``SparseConvTensor``: ``indices[i] = (b, z, y, x)`` is the
site of ``features[i]``. Every module of :mod:`parta2.sparse` returns a new
``SparseTensor`` that shares the input's ``indice_dict`` (the rulebook cache keyed
by ``indice_key``), so submanifold convolutions with the same key reuse one
rulebook and ``SparseInverseConv3d`` finds the pairs of its ``SparseConv3d``
anywhere later in the same network.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["SparseTensor"]


class SparseTensor:
    """Features on the active sites of a batch of 3D grids.

    Args:
        features: (N, C) float tensor (float32, float64, bfloat16, float16).
        indices: (N, 4) int32/int64 tensor of ``(b, z, y, x)``, unique rows, with
            ``0 <= b < batch_size`` and ``0 <= (z, y, x) < spatial_shape``
            (checked when a rulebook is first built).
        spatial_shape: ``(D, H, W)`` grid size (z, y, x).
        batch_size: B.
        indice_dict: the rulebook cache to share (``None``: a new, empty one).

    Attributes mirror spconv's (``features``, ``indices``, ``spatial_shape`` as a
    tuple, ``batch_size``, ``indice_dict``).
    """

    def __init__(
        self,
        features: torch.Tensor,
        indices: torch.Tensor,
        spatial_shape: Sequence[int],
        batch_size: int,
        indice_dict: dict | None = None,
    ):
        if features.dim() != 2:
            raise ValueError(f"features must be (N, C), got {tuple(features.shape)}")
        if indices.dim() != 2 or indices.shape[1] != 4:
            raise ValueError(f"indices must be (N, 4) [b, z, y, x], got {tuple(indices.shape)}")
        if indices.shape[0] != features.shape[0]:
            raise ValueError(
                f"{features.shape[0]} feature rows but {indices.shape[0]} index rows"
            )
        if indices.dtype not in (torch.int32, torch.int64):
            raise TypeError(f"indices must be int32 or int64, got {indices.dtype}")
        shape = tuple(int(s) for s in spatial_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(
                f"spatial_shape must be 3 positive ints (D, H, W), got {spatial_shape}")
        self.features = features
        self.indices = indices
        self.spatial_shape = shape
        # a symbolic size stays one while a graph is captured (e.g. the RoIs of stage II)
        self.batch_size = batch_size if isinstance(batch_size, torch.SymInt) else int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict
        # Sorted linear keys of this index set, per key padding (see rulebook.site_table).
        self._site_tables: dict = {}

    # ------------------------------------------------------------------ spconv API
    @property
    def spatial_size(self) -> int:
        """D * H * W."""
        d, h, w = self.spatial_shape
        return d * h * w

    def replace_feature(self, features: torch.Tensor) -> SparseTensor:
        """Same sites (and shared caches), new (N, C') features."""
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(
                f"replace_feature: {features.shape[0]} rows for {self.features.shape[0]} sites"
            )
        out = SparseTensor(features, self.indices, self.spatial_shape, self.batch_size,
                           self.indice_dict)
        out._site_tables = self._site_tables
        return out

    def find_indice_pair(self, key: str):
        """The cached rulebook entry of ``key`` (``None`` if absent), as spconv's."""
        return self.indice_dict.get(key)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """Scatter to a dense (B, C, D, H, W) tensor (``channels_first=False``: (B, D, H, W, C)).

        Empty sites are zero. Differentiable with respect to ``features``.
        """
        c = self.features.shape[1]
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, c))
        idx = self.indices.long()
        out = out.index_put((idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]), self.features)
        if channels_first:
            out = out.permute(0, 4, 1, 2, 3).contiguous()  # (B, C, D, H, W)
        return out

    # ------------------------------------------------------------------ helpers
    @classmethod
    def from_dense(cls, dense: torch.Tensor, channels_first: bool = True) -> SparseTensor:
        """Sites where any channel of a dense (B, C, D, H, W) tensor is non-zero."""
        x = dense.permute(0, 2, 3, 4, 1) if channels_first else dense  # (B, D, H, W, C)
        idx = (x != 0).any(-1).nonzero()
        feats = x[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]
        return cls(feats, idx.to(torch.int32), x.shape[1:4], x.shape[0])

    @property
    def device(self) -> torch.device:
        return self.features.device

    @property
    def dtype(self) -> torch.dtype:
        return self.features.dtype

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={self.features.shape[0]}, channels={self.features.shape[1]}, "
            f"spatial_shape={self.spatial_shape}, batch_size={self.batch_size}, "
            f"dtype={self.features.dtype}, device={self.features.device})"
        )
