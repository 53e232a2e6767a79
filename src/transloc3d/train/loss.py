"""Losses on a batch's embeddings and its positive / negative masks.

A loss takes ``(embeddings, positive_mask, negative_mask)`` and returns a :class:`LossOutput`;
how it picks its terms (a miner, or none) is its own business, so that training, multi-staged
backpropagation and distributed gathering work the same for any loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from transloc3d.errors import InputError
from transloc3d.train.miner import MINERS, Triplets


@dataclass
class LossOutput:
    """The loss and what the log reports of it."""

    loss: torch.Tensor
    #: Triplets mined, and those with a non-zero loss (the "active" ones).
    triplets: int
    active: int
    #: Mean anchor-positive and anchor-negative distances of the mined triplets.
    positive_distance: float
    negative_distance: float

    @property
    def active_share(self) -> float:
        return self.active / self.triplets if self.triplets else 0.0


def triplet_losses(
    embeddings: torch.Tensor, triplets: Triplets, margin: float, swap: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-triplet losses relu(d(a, p) - d_n + margin), d_n = min(d(a, n), d(p, n)) with
    ``swap`` else d(a, n); also d(a, p) and d(a, n)."""
    a = embeddings[triplets.anchors]
    p = embeddings[triplets.positives]
    n = embeddings[triplets.negatives]
    d_ap = torch.linalg.vector_norm(a - p, dim=1)
    d_an = torch.linalg.vector_norm(a - n, dim=1)
    d_neg = torch.minimum(d_an, torch.linalg.vector_norm(p - n, dim=1)) if swap else d_an
    return torch.relu(d_ap - d_neg + margin), d_ap, d_an


def _at_least_float32(x: torch.Tensor) -> torch.Tensor:
    # Half-precision embeddings (mixed precision) are compared in float32; float64 stays.
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


class TripletMarginLoss:
    """Triplet margin loss on mined triplets, averaged over the triplets with non-zero loss
    (0 when there are none), L2 distances on the raw (not normalised) embeddings."""

    def __init__(self, margin: float = 0.2, swap: bool = True, miner: str = "batch_hard"):
        self.margin = float(margin)
        self.swap = bool(swap)
        self.miner = MINERS[miner]()

    def __call__(
        self, embeddings: torch.Tensor, positive_mask: torch.Tensor, negative_mask: torch.Tensor
    ) -> LossOutput:
        triplets = self.miner(embeddings, positive_mask, negative_mask)
        losses, d_ap, d_an = triplet_losses(
            _at_least_float32(embeddings), triplets, self.margin, self.swap
        )
        active = losses > 0
        n_active = int(active.sum())
        loss = losses[active].sum() / n_active if n_active else losses.sum() * 0.0
        return LossOutput(
            loss,
            len(triplets),
            n_active,
            float(d_ap.detach().mean()) if len(triplets) else 0.0,
            float(d_an.detach().mean()) if len(triplets) else 0.0,
        )


#: Losses by name (``loss.name`` of the training config).
LOSSES = {"triplet": TripletMarginLoss}


def build_loss(loss_cfg, miner_cfg):
    """The loss of a training config's ``loss`` and ``miner`` sections."""
    if loss_cfg.name == "triplet":
        return TripletMarginLoss(loss_cfg.margin, loss_cfg.swap, miner_cfg.name)
    raise InputError(f"unknown loss {loss_cfg.name!r} (known: {', '.join(LOSSES)})")
