"""Training batches: read, augment and hand over the clouds of one rank's shard of a batch.

Every random draw of a batch comes from generators seeded by (seed, epoch, batch, slot), so a
batch's clouds do not depend on the number of workers, the rank count or whether the run was
resumed: the per-cloud augmentation of the cloud in global slot j and the batch's rotation /
flip are the same everywhere.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from transloc3d.data.benchmark.files import BIN_BYTES, read_bin
from transloc3d.errors import InputError
from transloc3d.train.augment import BatchAugment, CloudAugment
from transloc3d.train.sampler import shard

#: Slot number of a batch's own generator (the rotation and flip), beyond any cloud's slot.
BATCH_SLOT = 1 << 30


def torch_generator(seed: int, *key: int) -> torch.Generator:
    """A torch generator seeded from ``(seed, *key)`` through numpy's SeedSequence."""
    state = np.random.SeedSequence([seed, *key]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def augmenters(cfg) -> tuple[CloudAugment, BatchAugment] | None:
    """The per-cloud and per-batch augmentations of an ``augment`` config section."""
    if not cfg.enabled:
        return None
    cloud = CloudAugment(
        cfg.jitter_sigma,
        cfg.jitter_clip,
        cfg.max_remove,
        cfg.translate_sigma,
        cfg.erase_p,
        tuple(cfg.erase_area),
        tuple(cfg.erase_aspect),
    )
    return cloud, BatchAugment(cfg.max_rotation_deg, cfg.flip_x, cfg.flip_y)


def check_submap_files(root: Path, files: list[str]) -> None:
    """Refuse, before training starts, a missing file or one of the wrong size (names it)."""
    bad = []
    for rel in files:
        path = root / rel
        try:
            size = os.stat(path).st_size
        except FileNotFoundError:
            bad.append(f"{path}: missing")
            continue
        if size != BIN_BYTES:
            bad.append(f"{path}: {size} bytes, expected {BIN_BYTES} (4096 x 3 float64)")
    if bad:
        more = f"\n  ... and {len(bad) - 10} more" if len(bad) > 10 else ""
        raise InputError(
            f"{len(bad)} training submap(s) unusable:\n  " + "\n  ".join(bad[:10]) + more
        )


@dataclass
class ShardBatch:
    """One rank's part of a global batch."""

    epoch: int
    number: int
    #: The global batch's submap indices (every rank's shard, in rank order).
    indices: np.ndarray
    #: This rank's clouds (augmented), rows ``offset .. offset + len(clouds)`` of the batch.
    clouds: list[torch.Tensor]
    offset: int


class EpochBatches(Dataset):
    """Item ``(epoch, number, batch)``: this rank's shard of that batch, read and augmented.

    The batches come in through the keys (from :class:`EpochPlan`), not through the dataset's
    state, so that one set of persistent DataLoader workers serves every epoch."""

    def __init__(
        self,
        root: Path,
        files: list[str],
        seed: int,
        augment,
        rank: int = 0,
        world_size: int = 1,
    ):
        self.root, self.files, self.seed = Path(root), files, seed
        self.augment = augmenters(augment) if augment is not None else None
        self.rank, self.world_size = rank, world_size

    def __getitem__(self, key: tuple[int, int, np.ndarray]) -> ShardBatch:
        epoch, number, batch = key
        mine = shard(batch, self.rank, self.world_size)
        offset = sum(len(shard(batch, r, self.world_size)) for r in range(self.rank))
        clouds = []
        for j, idx in enumerate(mine):
            pts = torch.from_numpy(read_bin(self.root / self.files[idx])).float()
            if self.augment is not None:
                pts = self.augment[0](pts, torch_generator(self.seed, epoch, number, offset + j))
            clouds.append(pts)
        if self.augment is not None:
            g = torch_generator(self.seed, epoch, number, BATCH_SLOT)
            clouds = self.augment[1](clouds, g)
        return ShardBatch(epoch, number, batch, clouds, offset)


class EpochPlan(Sampler):
    """The keys of :class:`EpochBatches` for one epoch's batches from ``start`` on.

    The DataLoader asks its sampler in the main process, so :meth:`set` moves a loader with
    persistent workers to the next epoch. Workers made once matter on CPUs: a worker forked per
    epoch shares the trainer's heap copy-on-write, and the first step after each fork paid for
    copying it (10-13 s of a TransLoc3D step at batch 32, measured on 2 cores)."""

    def __init__(self):
        self.keys: list[tuple[int, int, np.ndarray]] = []

    def set(self, batches: list[np.ndarray], epoch: int, start: int = 0) -> None:
        self.keys = [(epoch, n, batches[n]) for n in range(start, len(batches))]

    def __iter__(self):
        return iter(self.keys)

    def __len__(self) -> int:
        return len(self.keys)


def identity_collate(item):
    """The DataLoader hands over items as they are (one item is a whole shard)."""
    return item
