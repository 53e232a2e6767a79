"""Efficient Channel Attention (ECA, Wang et al. 2020) on the voxels of each cloud."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from transloc3d.errors import InputError
from transloc3d.sparse import SparseTensor


def eca_kernel_size(channels: int, gamma: int = 2, b: int = 1) -> int:
    """ECA's adaptive kernel rule: the odd integer nearest above ``|(log2(C) + b) / gamma|``
    (k = 3 at 64 channels, 5 at 512)."""
    if channels < 1:
        raise InputError(f"channels must be positive, got {channels}")
    t = int(abs((math.log2(channels) + b) / gamma))
    return t if t % 2 else t + 1


class ECA(nn.Module):
    """Scale every channel by ``sigmoid(conv1d(mean over the cloud's voxels))``.

    The mean is taken per cloud over its own voxels only, so a cloud's output never depends on
    its batch-mates. The 1-D convolution runs across channels (one input and one output channel,
    no bias, zero padding), with the kernel size of :func:`eca_kernel_size` unless given.
    """

    def __init__(self, channels: int, kernel_size: int | None = None):
        super().__init__()
        self.channels = channels
        self.kernel_size = eca_kernel_size(channels) if kernel_size is None else kernel_size
        if self.kernel_size % 2 != 1:
            raise InputError(f"ECA needs an odd kernel size, got {self.kernel_size}")
        self.conv = nn.Conv1d(
            1, 1, self.kernel_size, padding=(self.kernel_size - 1) // 2, bias=False
        )

    def reset_parameters(self) -> None:
        self.conv.reset_parameters()

    def channel_weights(self, x: SparseTensor) -> torch.Tensor:
        """(B, C) weights in (0, 1), one row per cloud."""
        pooled = x.segment_mean()
        # The 1-in, 1-out channel convolution as windows times the kernel: on a (B, C) this
        # small, nn.Conv1d's library call costs more than the arithmetic (docs/models.md,
        # Design notes).
        pad = (self.kernel_size - 1) // 2
        windows = F.pad(pooled, (pad, pad)).unfold(1, self.kernel_size, 1)
        return torch.sigmoid(windows @ self.conv.weight.view(self.kernel_size))

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(x.scale_clouds(self.channel_weights(x)))

    def flop_count(self, args, output) -> int:
        x = args[0]
        return 2 * x.batch_size * self.channels * self.kernel_size

    def extra_repr(self) -> str:
        return f"{self.channels}, kernel_size={self.kernel_size}"
