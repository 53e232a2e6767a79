"""NetVLAD with context gating (the PointNetVLAD "loupe" variant), computed per cloud."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from transloc3d.errors import InputError
from transloc3d.modules.segments import segment_matmul_t
from transloc3d.sparse import SparseTensor


class ContextGating(nn.Module):
    """``y * sigmoid(BN(y W))`` (Miech et al. 2017)."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.weight = nn.Parameter(torch.empty(dim, dim))
        self.norm = nn.BatchNorm1d(dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.weight, 0.0, 1.0 / math.sqrt(self.dim))
        self.norm.reset_parameters()

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return y * torch.sigmoid(self.norm(y @ self.weight))

    def flop_count(self, args, output) -> int:
        return 2 * args[0].shape[0] * self.dim * self.dim


class NetVLAD(nn.Module):
    """NetVLAD over each cloud's voxels, then a linear projection, BN and context gating.

    Soft assignment: softmax over clusters of ``BN(x W)`` per voxel. Residual sums against
    learnable centres, ``V_b = A_b^T X_b - (sum_b A_b) c``, per cloud; each cluster's row is
    L2-normalised, the whole (flattened dimension-major, as the reference) L2-normalised,
    projected to ``output_dim`` and batch-normalised.
    """

    def __init__(self, feature_size: int, clusters: int, output_dim: int, gating: bool = True):
        super().__init__()
        self.feature_size = feature_size
        self.clusters = clusters
        self.output_dim = output_dim
        self.assign = nn.Parameter(torch.empty(feature_size, clusters))
        self.assign_norm = nn.BatchNorm1d(clusters)
        self.centres = nn.Parameter(torch.empty(feature_size, clusters))
        self.projection = nn.Parameter(torch.empty(clusters * feature_size, output_dim))
        self.out_norm = nn.BatchNorm1d(output_dim)
        self.gating = ContextGating(output_dim) if gating else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        std = 1.0 / math.sqrt(self.feature_size)  # the reference's scale for all three
        for p in (self.assign, self.centres, self.projection):
            nn.init.normal_(p, 0.0, std)
        self.assign_norm.reset_parameters()
        self.out_norm.reset_parameters()
        if self.gating is not None:
            self.gating.reset_parameters()

    def soft_assignment(self, x: SparseTensor) -> torch.Tensor:
        """(N, K) assignment of every voxel to the clusters (rows sum to 1)."""
        return torch.softmax(self.assign_norm(x.feats @ self.assign), dim=1)

    def vlad(self, x: SparseTensor) -> torch.Tensor:
        """(B, K, D) residual sums per cloud, before any normalisation."""
        a = self.soft_assignment(x)
        return segment_matmul_t(x, a, x.feats) - x.segment_sum(a).unsqueeze(2) * self.centres.t()

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return self.project(self.aggregate(x))

    def aggregate(self, x: SparseTensor) -> torch.Tensor:
        """(B, K * D) normalised VLAD vectors: the per-voxel part, before the projection."""
        if x.num_channels != self.feature_size:
            raise InputError(f"NetVLAD expects {self.feature_size} channels, got {x.num_channels}")
        v = F.normalize(self.vlad(x), dim=2)
        return F.normalize(v.transpose(1, 2).reshape(x.batch_size, -1), dim=1)

    def project(self, v: torch.Tensor) -> torch.Tensor:
        """(B, output_dim) descriptors of (B, K * D) VLAD vectors: projection, BN, gating. The
        projection's weight (K * D * output_dim floats) is read once per call whatever B is,
        so callers that split a batch should project the whole batch at once."""
        y = self.out_norm(v @ self.projection)
        return self.gating(y) if self.gating is not None else y

    def flop_count(self, args, output) -> int:
        n, b = len(args[0]), args[0].batch_size
        kd = self.clusters * self.feature_size
        return 2 * (2 * n * kd + b * kd * self.output_dim)

    def extra_repr(self) -> str:
        return f"{self.feature_size}, clusters={self.clusters}, output_dim={self.output_dim}"
