"""A torch Dataset over benchmark submaps: item i is a (4096, 3) float32 tensor in [-1, 1]."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch.utils.data import Dataset

from transloc3d.data.benchmark.files import read_bin


class SubmapDataset(Dataset):
    """Submaps given as paths relative to ``root``; each read is validated (see ``read_bin``).

    ``transform`` (e.g. an augmentation) maps the (4096, 3) tensor to an (m, 3) tensor.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        files: Sequence[str],
        transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ):
        self.root = Path(root)
        self.files = list(files)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> torch.Tensor:
        pts = torch.from_numpy(read_bin(self.root / self.files[i])).float()
        return self.transform(pts) if self.transform is not None else pts


def collate_clouds(batch: list[torch.Tensor]) -> list[torch.Tensor]:
    """Keep a batch as a list of (n_i, 3) clouds, the form the models take."""
    return list(batch)
