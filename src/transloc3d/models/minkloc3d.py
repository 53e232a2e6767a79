"""MinkLoc3D (Komorowski 2021): a sparse feature pyramid of residual blocks and GeM pooling."""

from __future__ import annotations

import math

from torch import nn

from transloc3d.models.base import PlaceRecognitionNet
from transloc3d.models.config import MinkLoc3DConfig
from transloc3d.modules import BasicBlock, GeM
from transloc3d.sparse import SparseConv3d, SparseConvTranspose3d, SparseTensor, conv_bn_relu


class MinkLoc3D(PlaceRecognitionNet):
    """The MinkLoc3D network of a :class:`MinkLoc3DConfig` (defaults: the published model).

    Bottom-up: conv0 (k5) + BN + ReLU, then per level a k2 s2 convolution + BN + ReLU and
    ``layers[i]`` residual blocks to ``planes[i]`` channels. Top-down: a 1^3 lateral conv of the
    top level to ``feature_size``, then ``num_top_down`` times a k2 s2 transposed conv plus the
    1^3 lateral conv of the level below. GeM pools the result.
    """

    def __init__(self, config: MinkLoc3DConfig | None = None):
        config = MinkLoc3DConfig() if config is None else config
        super().__init__(config)
        planes, feat = config.planes, config.feature_size
        eca = config.block == "eca"
        self.conv0 = conv_bn_relu(config.in_channels, planes[0], config.conv0_kernel_size)
        self.down = nn.ModuleList()
        self.blocks = nn.ModuleList()
        inplanes = planes[0]
        for plane, n in zip(planes, config.layers, strict=True):
            self.down.append(conv_bn_relu(inplanes, inplanes, 2, stride=2))
            blocks = []
            for _ in range(n):
                blocks.append(BasicBlock(inplanes, plane, eca=eca))
                inplanes = plane
            self.blocks.append(nn.Sequential(*blocks))
        # Lateral 1^3 convs: the top level, then one per top-down step (the level below it, or
        # conv0's output when the pyramid goes all the way down).
        levels = len(planes)
        lateral_in = [planes[-1]] + [
            planes[levels - 2 - i] if levels - 2 - i >= 0 else planes[0]
            for i in range(config.num_top_down)
        ]
        self.lateral = nn.ModuleList(SparseConv3d(c, feat, 1) for c in lateral_in)
        self.up = nn.ModuleList(
            SparseConvTranspose3d(feat, feat, 2, stride=2) for _ in range(config.num_top_down)
        )
        self.pooling = GeM(config.gem_p)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Draw every parameter afresh as the reference's training starts.

        The reference (ResNetBase.weight_initialization, MinkowskiEngine 0.5.4, 0.4.3 alike)
        draws each ``MinkowskiConvolution`` kernel with MinkowskiEngine's Kaiming-normal,
        fan-out mode, ReLU gain: std = sqrt(2 / fan_out) (:func:`_kaiming_fan_out`). Its
        transposed convolutions are no ``MinkowskiConvolution``, so they keep the engine's
        default U(-b, b), b = 1 / sqrt(out_channels * kernel_volume). BN, GeM and ECA keep
        their own rules.
        """
        for m in self.modules():
            if isinstance(m, SparseConvTranspose3d):
                bound = 1.0 / math.sqrt(m.out_channels * m.kernel_volume)
                nn.init.uniform_(m.weight, -bound, bound)
                if m.bias is not None:
                    nn.init.uniform_(m.bias, -bound, bound)
            elif isinstance(m, SparseConv3d):
                # ME's kaiming_normal_ touches the kernel only; a bias keeps the default.
                m.reset_parameters()
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / _kaiming_fan_out(m)))
            elif m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()

    @property
    def descriptor_size(self) -> int:
        return self.config.feature_size

    def descriptors(self, x: SparseTensor, return_aux: bool = False):
        cfg = self.config
        x = self.conv0(x)
        levels = len(cfg.planes)
        # Keep the outputs the top-down pass adds back: levels L-1-td .. L-2 (and conv0's).
        kept: list[SparseTensor] = [x] if cfg.num_top_down == levels else []
        for i, (down, blocks) in enumerate(zip(self.down, self.blocks, strict=True)):
            x = blocks(down(x))
            if levels - 1 - cfg.num_top_down <= i < levels - 1:
                kept.append(x)
        y = self.lateral[0](x)
        for i, up in enumerate(self.up):
            skip = kept[-1 - i]
            y = up(y, out_coords=skip)
            y = y.replace(y.feats + self.lateral[i + 1](skip).feats)
        desc = self.pooling(y)
        if return_aux:
            return desc, {"local_features": y}
        return desc


def _kaiming_fan_out(conv: SparseConv3d) -> int:
    """The fan-out MinkowskiEngine's ``kaiming_normal_`` reads from the reference's kernel.

    A kernel is stored (kernel_volume, in, out) and its fan-out is ``out * kernel_volume``,
    except a 1^3 stride-1 kernel: MinkowskiEngine stores it as an (in, out) matrix, and a 2-D
    tensor counts as a linear layer whose fan-out is its first size, ``in_channels``.
    """
    if conv.kernel_volume == 1 and conv.stride == 1:
        return conv.in_channels
    return conv.out_channels * conv.kernel_volume
