"""Residual blocks on sparse voxels (MinkowskiEngine's BasicBlock), optionally with ECA."""

from __future__ import annotations

from torch import nn

from transloc3d.modules.eca import ECA
from transloc3d.sparse import BatchNorm, SparseConv3d, SparseSequential, SparseTensor, conv_norm


class BasicBlock(nn.Module):
    """conv3 - BN - ReLU - conv3 - BN (- ECA), plus the input (through a 1^3 conv and BN when
    the channel count changes), then ReLU."""

    def __init__(self, in_channels: int, out_channels: int, eca: bool = False):
        super().__init__()
        self.conv1 = SparseConv3d(in_channels, out_channels, 3)
        self.norm1 = BatchNorm(out_channels)
        self.conv2 = SparseConv3d(out_channels, out_channels, 3)
        self.norm2 = BatchNorm(out_channels)
        self.eca = ECA(out_channels) if eca else None
        self.downsample = None
        if in_channels != out_channels:
            self.downsample = SparseSequential(
                SparseConv3d(in_channels, out_channels, 1), BatchNorm(out_channels)
            )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = conv_norm(self.conv1, self.norm1, x)
        out = conv_norm(self.conv2, self.norm2, out.replace(out.feats.relu()))
        if self.eca is not None:
            out = self.eca(out)
        residual = x if self.downsample is None else self.downsample(x)
        return out.replace((out.feats + residual.feats).relu())
