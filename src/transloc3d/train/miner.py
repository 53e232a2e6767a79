"""Batch-hard mining with positive and negative masks: per anchor, the farthest positive and
the nearest negative of the batch.

Why not pytorch-metric-learning: its miners derive positives and negatives from class labels, so
every pair is one or the other. Here a pair between 10 and 50 m apart is neither (too far to be
the same place, too near to be sure it is another), which labels cannot express: the masks come
from the positions, and this miner takes them as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from transloc3d.errors import InputError


@dataclass
class Triplets:
    """Index triplets into the batch: anchors[i], positives[i], negatives[i]."""

    anchors: torch.Tensor
    positives: torch.Tensor
    negatives: torch.Tensor

    def __len__(self) -> int:
        return int(self.anchors.numel())


def pairwise_distances(x: torch.Tensor) -> torch.Tensor:
    """(B, B) Euclidean distances between the rows of ``x`` (exact differences, no expansion)."""
    return torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")


class BatchHardMiner:
    """Per anchor: the farthest positive and the nearest negative, on detached embeddings.

    ``positive_mask[i, j]``: j is a positive of i (never i itself); ``negative_mask[i, j]``: j
    is a negative of i. Anchors lacking either are skipped. Ties go to the lowest index.
    """

    def __call__(
        self, embeddings: torch.Tensor, positive_mask: torch.Tensor, negative_mask: torch.Tensor
    ) -> Triplets:
        with torch.no_grad():
            b = embeddings.shape[0]
            if positive_mask.shape != (b, b) or negative_mask.shape != (b, b):
                raise InputError(
                    f"masks must be ({b}, {b}), got {tuple(positive_mask.shape)} and "
                    f"{tuple(negative_mask.shape)}"
                )
            pos = positive_mask.to(embeddings.device, torch.bool).clone()
            pos.fill_diagonal_(False)
            neg = negative_mask.to(embeddings.device, torch.bool)
            e = embeddings.detach()
            d = pairwise_distances(e if e.dtype == torch.float64 else e.float())
            # torch.max / torch.min return the first index among equal values.
            far = torch.where(pos, d, torch.full_like(d, -1.0)).max(dim=1)
            near = torch.where(neg, d, torch.full_like(d, float("inf"))).min(dim=1)
            keep = pos.any(1) & neg.any(1)
            anchors = torch.nonzero(keep).flatten()
            return Triplets(anchors, far.indices[anchors], near.indices[anchors])


#: Miners by name (``miner.name`` of the training config).
MINERS = {"batch_hard": BatchHardMiner}
