"""TransLoc3D (Xu et al. 2021): sparse conv stem, adaptive receptive fields, external
transformer and NetVLAD with context gating."""

from __future__ import annotations

import math

from torch import nn

from transloc3d.models.base import PlaceRecognitionNet
from transloc3d.models.config import TransLoc3DConfig
from transloc3d.modules import AdaptiveReceptiveField, ExternalTransformer, NetVLAD
from transloc3d.modules.attention import linear_bn_relu
from transloc3d.sparse import SparseConv3d, SparseTensor, conv_bn_relu


class TransLoc3D(PlaceRecognitionNet):
    """The TransLoc3D network of a :class:`TransLoc3DConfig` (defaults: the paper's).

    Children: ``stem`` (Conv0 k5 s1, Conv1 k2 s2, each BN + ReLU), ``arf``
    (:class:`AdaptiveReceptiveField`, or ``None``), ``transformer``
    (:class:`ExternalTransformer`, or a linear-BN-ReLU projection without it) and ``pooling``
    (:class:`NetVLAD`).

    ``forward(x, return_aux=True)`` returns ``(descriptors, aux)`` with ``aux["arf_weights"]``
    the (N, branches, C) point-wise branch weights (``None`` without ARF or reweighting) on the
    voxels of ``aux["arf_features"]`` (the ARF output, tensor stride 2; its ``coords`` locate the
    rows), and ``aux["local_features"]`` the (N, feature_size) features NetVLAD pools.
    """

    def __init__(self, config: TransLoc3DConfig | None = None):
        config = TransLoc3DConfig() if config is None else config
        super().__init__(config)
        c = config.channels
        self.stem = nn.Sequential(
            conv_bn_relu(config.in_channels, c, config.conv0_kernel_size),
            conv_bn_relu(c, c, 2, stride=2),
        )
        self.arf = None
        if config.arf:
            self.arf = AdaptiveReceptiveField(
                c, config.branches, config.eca, config.reweighting, config.dilated
            )
        if config.transformer:
            sizes = config.memory_sizes[: config.attention_layers]
            self.transformer = ExternalTransformer(c, sizes, config.heads, config.feature_size)
        else:
            self.transformer = linear_bn_relu(c, config.feature_size)
        self.pooling = NetVLAD(
            config.feature_size, config.clusters, config.output_dim, config.gating
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Draw every parameter afresh as the reference's training starts.

        The reference sets no rule for its sparse convolutions, so they start from
        MinkowskiEngine 0.4.3's default (its pinned version): U(-b, b) with
        b = 1 / sqrt(in_channels * kernel_volume), 1^3 kernels included. Applied here rather
        than left to the engine's default so that the model's start does not move with it.
        The other blocks' own ``reset_parameters`` follow the reference (memory, NetVLAD,
        gating), or are PyTorch's defaults where the reference uses those (linear layers,
        ECA's 1-D conv, BN).
        """
        for m in self.modules():
            if isinstance(m, SparseConv3d):
                _uniform_fan_in(m)
            elif m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()

    @property
    def descriptor_size(self) -> int:
        return self.config.output_dim

    def descriptors(self, x: SparseTensor, return_aux: bool = False):
        x = self.stem(x)
        weights = None
        if self.arf is not None:
            if return_aux:
                x, weights = self.arf(x, return_weights=True)
            else:
                x = self.arf(x)
        local = self.transformer(x)
        desc = self.pooling(local)
        if return_aux:
            return desc, {"arf_weights": weights, "arf_features": x, "local_features": local}
        return desc

    def cloud_vectors(self, x: SparseTensor):
        """NetVLAD's normalised (B, clusters * feature_size) vectors, before its projection."""
        x = self.stem(x)
        if self.arf is not None:
            x = self.arf(x)
        return self.pooling.aggregate(self.transformer(x))

    def head(self, v):
        return self.pooling.project(v)


def _uniform_fan_in(conv: SparseConv3d) -> None:
    # MinkowskiEngine's default of a forward convolution (a transposed one would count its
    # output channels instead; TransLoc3D has none).
    bound = 1.0 / math.sqrt(conv.in_channels * conv.kernel_volume)
    nn.init.uniform_(conv.weight, -bound, bound)
    if conv.bias is not None:
        nn.init.uniform_(conv.bias, -bound, bound)
