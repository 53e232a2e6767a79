"""TransLoc3D (Xu et al. 2021): sparse conv stem, adaptive receptive fields, external
transformer and NetVLAD with context gating."""

from __future__ import annotations

from torch import nn

from transloc3d.models.base import PlaceRecognitionNet
from transloc3d.models.config import TransLoc3DConfig
from transloc3d.modules import AdaptiveReceptiveField, ExternalTransformer, NetVLAD
from transloc3d.modules.attention import linear_bn_relu
from transloc3d.sparse import SparseTensor, conv_bn_relu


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
