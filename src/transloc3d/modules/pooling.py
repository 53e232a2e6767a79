"""Global pooling of each cloud's voxel features."""

from __future__ import annotations

import torch
from torch import nn

from transloc3d.sparse import SparseTensor


class GeM(nn.Module):
    """Generalised mean pooling per cloud, ``mean(clamp(x, eps)^p)^(1/p)``, with learnable p."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.init_p = p
        self.eps = eps
        self.p = nn.Parameter(torch.empty(1))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.constant_(self.p, self.init_p)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        # x^p as exp(p log x) (x >= eps > 0): PyTorch's pow with a tensor exponent takes a
        # scalar path per element on CPU, the exp and log are vectorised (docs/models.md).
        powered = x.feats.clamp(min=self.eps).log().mul(self.p).exp()
        return x.segment_mean(powered).pow(1.0 / self.p)

    def extra_repr(self) -> str:
        return f"p={self.init_p}, eps={self.eps}"
