"""Stage-I backbones: the sparse 3D UNet, the BEV map and the 2D RPN backbone.

Shape shorthand: B batch, V non-empty voxels, C channels, (D, H, W) = (nz, ny, nx)
voxel grid, (H8, W8) the BEV map at stride 8.

Sparse UNet (paper §3.4, Fig. 5; OpenPCDet ``UNetV2``)::

    input (V, 4) ─ SubM 4→16 ─ SubM 16→16                      x1  stride 1   16
                 ─ SpConv s2 16→32 ─ SubM ×2                    x2  stride 2   32
                 ─ SpConv s2 32→64 ─ SubM ×2                    x3  stride 4   64
                 ─ SpConv s2 64→64 (z pad 0) ─ SubM ×2          x4  stride 8   64
    decoder: up4(lat x4, bottom x4) → up3(x3, ·) → up2(x2, ·) → up1(x1, ·)
             widths 64-64-32-16 (anchor, "residual" fusion) or 128×4 (free, "concat").

The grid is padded by one voxel in z (``Z_PAD``, OpenPCDet's
``grid_size[::-1] + [1, 0, 0]``) so that the KITTI grid of 40 z-voxels gives
the encoder z sizes 41 → 21 → 11 → 5 and the BEV conv (kernel (3,1,1),
stride (2,1,1)) height 2: BEV channels 128 × 2 = 256.

Every sparse conv is followed by BatchNorm1d + ReLU on the features
(OpenPCDet: eps 1e-3, momentum 0.01), every 2D conv by BatchNorm2d + ReLU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from parta2 import sparse as sp
from parta2.machine import has_native_bf16
from parta2.model.config import BackboneConfig, RPNConfig

__all__ = [
    "Z_PAD",
    "NormConfig",
    "SparseUNet",
    "UNetOutput",
    "BEVEncoder",
    "RPNBackbone2D",
    "sparse_grid_shape",
]

#: extra z voxels added on top of the grid (OpenPCDet ``sparse_shape = grid[::-1] + [1, 0, 0]``).
Z_PAD = 1


@dataclass(frozen=True)
class NormConfig:
    """BatchNorm settings shared by the backbone (OpenPCDet: eps 1e-3, momentum 0.01)."""

    eps: float = 1e-3
    momentum: float = 0.01


def sparse_grid_shape(spatial_shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """(D, H, W) of the voxel grid -> (D + Z_PAD, H, W) of the sparse tensor."""
    d, h, w = (int(s) for s in spatial_shape)
    return (d + Z_PAD, h, w)


class SparseConvBlock(nn.Module):
    """A sparse conv (SubM / strided / inverse) + BatchNorm1d + ReLU on its features."""

    def __init__(self, conv: nn.Module, out_channels: int, norm: NormConfig, relu: bool = True):
        super().__init__()
        self.conv = conv
        self.bn = nn.BatchNorm1d(out_channels, eps=norm.eps, momentum=norm.momentum)
        self.relu = nn.ReLU() if relu else nn.Identity()

    def forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        x = self.conv(x)
        return x.replace_feature(self.relu(self.bn(x.features)))


def subm(cin: int, cout: int, key: str, norm: NormConfig) -> SparseConvBlock:
    """SubM 3x3x3 conv + BN + ReLU."""
    return SparseConvBlock(sp.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=key), cout, norm)


def down(cin: int, cout: int, key: str, norm: NormConfig, padding=1) -> SparseConvBlock:
    """Stride-2 3x3x3 sparse conv + BN + ReLU."""
    conv = sp.SparseConv3d(cin, cout, 3, stride=2, padding=padding, bias=False, indice_key=key)
    return SparseConvBlock(conv, cout, norm)


def inverse(cin: int, cout: int, key: str, norm: NormConfig) -> SparseConvBlock:
    """Inverse of the stride-2 conv ``key`` (restores its input's active set) + BN + ReLU."""
    conv = sp.SparseInverseConv3d(cin, cout, 3, indice_key=key, bias=False)
    return SparseConvBlock(conv, cout, norm)


class SparseBasicBlock(nn.Module):
    """Residual block of two SubM convs: ``relu(x + bn(subm(relu(bn(subm(x))))))``."""

    def __init__(self, channels: int, key: str, norm: NormConfig):
        super().__init__()
        self.conv1 = subm(channels, channels, key, norm)
        self.conv2 = SparseConvBlock(
            sp.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=key),
            channels, norm, relu=False,
        )

    def forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        out = self.conv2(self.conv1(x))
        return out.replace_feature(torch.relu(out.features + x.features))


def channel_reduction(features: Tensor, out_channels: int) -> Tensor:
    """(V, C) -> (V, out) summing groups of ``C // out`` adjacent channels (C % out == 0)."""
    n, c = features.shape
    if c % out_channels != 0:
        raise ValueError(f"channel_reduction: {c} channels do not divide into {out_channels}")
    return features.view(n, out_channels, c // out_channels).sum(dim=2)


class ResidualUpBlock(nn.Module):
    """The paper's sparse up-sampling block (Fig. 5; DESIGN.md §4).

    ``t = basic_block(lateral)``; ``x = cat(bottom, t)``; ``m = subm(x)`` to
    ``width``; ``x = m + channel_reduction(x)``; then ``up`` (the level's
    inverse conv, or a SubM conv for the last block).
    """

    def __init__(self, lateral_ch: int, bottom_ch: int, width: int, up: nn.Module, key: str,
                 norm: NormConfig):
        super().__init__()
        self.width = width
        self.trans = SparseBasicBlock(lateral_ch, key, norm)
        self.merge = subm(lateral_ch + bottom_ch, width, key, norm)
        self.up = up

    def forward(self, lateral: sp.SparseTensor, bottom: sp.SparseTensor) -> sp.SparseTensor:
        t = self.trans(lateral)
        cat = torch.cat([bottom.features, t.features], dim=1)  # (V_level, Cb + Cl)
        m = self.merge(t.replace_feature(cat))
        x = m.replace_feature(m.features + channel_reduction(cat, self.width))
        return self.up(x)


class ConcatUpBlock(nn.Module):
    """Part-A²-free fusion: ``x = cat(bottom, lateral)``; ``subm`` to ``width``; ``up``."""

    def __init__(self, lateral_ch: int, bottom_ch: int, width: int, up: nn.Module, key: str,
                 norm: NormConfig):
        super().__init__()
        self.merge = subm(lateral_ch + bottom_ch, width, key, norm)
        self.up = up

    def forward(self, lateral: sp.SparseTensor, bottom: sp.SparseTensor) -> sp.SparseTensor:
        cat = torch.cat([bottom.features, lateral.features], dim=1)
        return self.up(self.merge(lateral.replace_feature(cat)))


@dataclass
class UNetOutput:
    """What the sparse UNet hands on.

    Attributes:
        point_features: (V, C) decoder features of every input voxel, in the
            order of the input ``voxel_coords``.
        encoded: the encoder output x4 at stride 8 (for the BEV map).
        encoder: [x1, x2, x3, x4] sparse tensors of the encoder levels.
    """

    point_features: Tensor
    encoded: sp.SparseTensor
    encoder: list[sp.SparseTensor]


class SparseUNet(nn.Module):
    """Sparse 3D encoder-decoder on the voxels (paper §3.1.1, §3.4)."""

    def __init__(self, cfg: BackboneConfig, norm: NormConfig | None = None):
        super().__init__()
        norm = norm or NormConfig()
        e1, e2, e3, e4 = cfg.encoder_channels
        assert cfg.decoder_channels is not None and cfg.decoder_fusion is not None
        d4, d3, d2, d1 = cfg.decoder_channels  # widths of up4, up3, up2, up1
        self.out_channels = d1
        self.input_channels = int(cfg.input_channels)
        self.conv_input = subm(cfg.input_channels, e1, "subm1", norm)
        self.conv1 = subm(e1, e1, "subm1", norm)
        self.conv2 = nn.Sequential(down(e1, e2, "spconv2", norm), subm(e2, e2, "subm2", norm),
                                   subm(e2, e2, "subm2", norm))
        self.conv3 = nn.Sequential(down(e2, e3, "spconv3", norm), subm(e3, e3, "subm3", norm),
                                   subm(e3, e3, "subm3", norm))
        # z padding 0 at the last down-sampling (OpenPCDet): 11 -> 5 z cells on KITTI
        self.conv4 = nn.Sequential(down(e3, e4, "spconv4", norm, padding=(0, 1, 1)),
                                   subm(e4, e4, "subm4", norm), subm(e4, e4, "subm4", norm))
        block = ResidualUpBlock if cfg.decoder_fusion == "residual" else ConcatUpBlock
        # up_k: lateral x_k, bottom = previous decoder output; inverse conv to the next width
        self.up4 = block(e4, e4, d4, inverse(d4, d3, "spconv4", norm), "subm4", norm)
        self.up3 = block(e3, d3, d3, inverse(d3, d2, "spconv3", norm), "subm3", norm)
        self.up2 = block(e2, d2, d2, inverse(d2, d1, "spconv2", norm), "subm2", norm)
        self.up1 = block(e1, d1, d1, subm(d1, d1, "subm1", norm), "subm1", norm)

    def forward(self, voxel_features: Tensor, voxel_coords: Tensor,
                spatial_shape: tuple[int, int, int], batch_size: int) -> UNetOutput:
        """
        Args:
            voxel_features: (V, 4) float mean ``x, y, z, intensity``; the first
                ``backbone.input_channels`` columns are used (3: coordinates only).
            voxel_coords: (V, 4) int ``(b, z, y, x)``.
            spatial_shape: (D, H, W) of the voxel grid (``Batch.spatial_shape``).
            batch_size: B.
        """
        if voxel_features.shape[1] != self.input_channels:
            voxel_features = voxel_features[:, : self.input_channels]
        x = sp.SparseTensor(voxel_features, voxel_coords.int(), list(sparse_grid_shape(spatial_shape)),
                            batch_size)
        x1 = self.conv1(self.conv_input(x))
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        x4 = self.conv4(x3)
        u = self.up4(x4, x4)
        u = self.up3(x3, u)
        u = self.up2(x2, u)
        u = self.up1(x1, u)
        feats = _align_to(u, x)
        return UNetOutput(point_features=feats, encoded=x4, encoder=[x1, x2, x3, x4])


def _align_to(out: sp.SparseTensor, ref: sp.SparseTensor) -> Tensor:
    """Features of ``out`` in the row order of ``ref`` (same active set, maybe permuted)."""
    if out.indices is ref.indices or (
            out.indices.shape == ref.indices.shape and torch.equal(out.indices, ref.indices)):
        return out.features
    shape = [int(s) for s in ref.spatial_shape]

    def keys(idx: Tensor) -> Tensor:
        idx = idx.long()
        return ((idx[:, 0] * shape[0] + idx[:, 1]) * shape[1] + idx[:, 2]) * shape[2] + idx[:, 3]

    k_out, k_ref = keys(out.indices), keys(ref.indices)
    order = torch.argsort(k_out)
    pos = torch.searchsorted(k_out[order], k_ref)
    pos = pos.clamp(max=k_out.numel() - 1)
    rows = order[pos]
    if not torch.equal(k_out[rows], k_ref):
        raise RuntimeError("sparse UNet output does not cover the input voxels")
    return out.features[rows]


class BEVEncoder(nn.Module):
    """Encoder output (stride 8) -> z-down sparse conv -> dense BEV map, height folded into C.

    Output (B, bev_channels * bev_height, H8, W8) with channel index ``c * height + z``
    (OpenPCDet ``HeightCompression``).
    """

    def __init__(self, in_channels: int, cfg: BackboneConfig, norm: NormConfig | None = None):
        super().__init__()
        norm = norm or NormConfig()
        self.height = cfg.bev_height
        self.out_channels = cfg.bev_channels * cfg.bev_height
        conv = sp.SparseConv3d(in_channels, cfg.bev_channels, (3, 1, 1), stride=(2, 1, 1), padding=0,
                               bias=False, indice_key="spconv_down2")
        self.conv_out = SparseConvBlock(conv, cfg.bev_channels, norm)

    def forward(self, encoded: sp.SparseTensor) -> Tensor:
        z_in = int(encoded.spatial_shape[0])
        d = (z_in - 3) // 2 + 1  # kernel 3, stride 2, padding 0 along z
        if d != self.height:
            raise ValueError(
                f"BEV map has height {d} (encoder z size {z_in}), the config expects {self.height} "
                f"(backbone.bev_height); a z grid of 40..55 voxels gives height 2"
            )
        dense = self.conv_out(encoded).dense()  # (B, C, D8, H8, W8)
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w)


class RPNBackbone2D(nn.Module):
    """SECOND-style 2D backbone (OpenPCDet ``BaseBEVBackbone``; DESIGN.md §4).

    block i: 3x3 conv (stride s_i) C_in -> F_i, then ``layer_nums[i]`` 3x3 convs F_i;
    deblock i: transposed conv (stride u_i) F_i -> U_i; outputs concatenated.
    (B, 256, H8, W8) -> (B, sum U_i = 512, H8, W8).
    """

    def __init__(self, in_channels: int, cfg: RPNConfig, norm: NormConfig | None = None):
        super().__init__()
        norm = norm or NormConfig()
        self.cfg = cfg

        def bn(c: int) -> nn.BatchNorm2d:
            return nn.BatchNorm2d(c, eps=norm.eps, momentum=norm.momentum)

        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c_in = in_channels
        total_stride = 1
        for n_layers, stride, width, up_stride, up_width in zip(
            cfg.layer_nums, cfg.layer_strides, cfg.num_filters, cfg.upsample_strides,
            cfg.num_upsample_filters,
        ):
            layers: list[nn.Module] = [nn.ZeroPad2d(1), nn.Conv2d(c_in, width, 3, stride, 0, bias=False),
                                       bn(width), nn.ReLU()]
            for _ in range(n_layers):
                layers += [nn.Conv2d(width, width, 3, padding=1, bias=False), bn(width), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            total_stride *= stride
            if up_stride != total_stride:
                raise ValueError(
                    f"rpn: upsample stride {up_stride} must equal the block's total stride {total_stride}"
                )
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(width, up_width, up_stride, stride=up_stride, bias=False),
                bn(up_width), nn.ReLU(),
            ))
            c_in = width
        self.out_channels = sum(cfg.num_upsample_filters)
        #: ``cfg.bf16_autocast`` resolved when built: ``"auto"`` follows the CPU
        #: (:func:`parta2.machine.has_native_bf16`)
        self.bf16_autocast = (has_native_bf16() if cfg.bf16_autocast == "auto"
                              else bool(cfg.bf16_autocast))
        self.channels_last = (self.bf16_autocast if cfg.channels_last == "auto"
                              else bool(cfg.channels_last))

    def forward(self, bev: Tensor) -> Tensor:
        """(B, C, H8, W8) -> (B, 512, H8, W8) in the dtype of ``bev`` (bf16 autocast inside if
        configured; channels_last memory format with ``channels_last``)."""
        if self.channels_last:
            bev = bev.contiguous(memory_format=torch.channels_last)
        bf16 = self.bf16_autocast and bev.device.type == "cpu"
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            ups = []
            x = bev
            recompute = self.cfg.checkpoint and self.training and torch.is_grad_enabled()
            for block, deblock in zip(self.blocks, self.deblocks):
                if recompute:  # keep only block outputs; recompute the insides in backward
                    x = checkpoint(block, x, use_reentrant=False)
                    ups.append(checkpoint(deblock, x, use_reentrant=False))
                else:
                    x = block(x)
                    ups.append(deblock(x))
            out = torch.cat(ups, dim=1)
        # back to the input's dtype (bf16 autocast computes in bfloat16); channels_last stays so:
        # the anchor head reads it as (B, H, W, C)
        return out.to(bev.dtype)
