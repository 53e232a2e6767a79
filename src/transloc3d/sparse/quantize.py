"""From points to voxels: quantisation and batching of clouds."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from transloc3d.sparse.coords import COORD_LIMIT, CoordinateSet, pack_keys, unpack_keys
from transloc3d.sparse.tensor import SparseTensor


def _check_points(points: torch.Tensor, name: str) -> None:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be floating point (x, y, z), got {points.dtype}")
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise ValueError(f"{name} is empty: a cloud needs at least one point")
    if not bool(torch.isfinite(points).all()):
        bad = int((~torch.isfinite(points)).any(1).sum())
        raise ValueError(f"{name} has {bad} point(s) with NaN or infinite coordinates")


def quantize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxelise one cloud: ``floor(points / voxel_size)``, duplicates removed.

    Returns the unique voxel coordinates, int32 (m, 3) in lexicographic order, and for every point
    the row of its voxel, int64 (n,).
    """
    _check_points(points, "points")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    grid = torch.floor(points.to(torch.float64) / voxel_size)
    lim = float(grid.abs().max())
    if lim > COORD_LIMIT:
        raise ValueError(
            f"points reach {lim:.0f} voxels from the origin at voxel_size={voxel_size}, beyond "
            f"the hash range of {COORD_LIMIT}; use a larger voxel size or normalise the cloud"
        )
    c = torch.zeros(points.shape[0], 4, dtype=torch.int64, device=points.device)
    c[:, 1:] = grid.to(torch.int64)
    keys, inverse = torch.unique(pack_keys(c), sorted=True, return_inverse=True)
    return unpack_keys(keys)[:, 1:], inverse


def collate(
    clouds: Sequence[torch.Tensor],
    voxel_size: float,
    feats: Sequence[torch.Tensor] | None = None,
) -> tuple[SparseTensor, list[torch.Tensor]]:
    """Quantise several clouds into one :class:`SparseTensor` with a batch index.

    Every voxel gets feature 1.0 (the TransLoc3D input) unless per-point ``feats`` are given, in
    which case a voxel carries the mean of its points' features. Also returns, per cloud, the row of
    every point's voxel in the batched tensor. Voxels are ordered by (batch, x, y, z).
    """
    if len(clouds) == 0:
        raise ValueError("collate needs at least one cloud")
    rows, inverses, feat_rows, offset = [], [], [], 0
    device = clouds[0].device
    for b, pts in enumerate(clouds):
        try:
            _check_points(pts, f"cloud {b}")
            coords, inv = quantize(pts, voxel_size)
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"cloud {b}: {exc}") from None
        rows.append(torch.cat([torch.full_like(coords[:, :1], b), coords], 1))
        inverses.append(inv + offset)
        if feats is not None:
            f = feats[b]
            if f.shape[0] != pts.shape[0]:
                raise ValueError(f"cloud {b}: {pts.shape[0]} points but {f.shape[0]} feature rows")
            f = f.reshape(f.shape[0], -1)
            s = f.new_zeros(coords.shape[0], f.shape[1]).index_add_(0, inv, f)
            n = torch.bincount(inv, minlength=coords.shape[0]).clamp(min=1)
            feat_rows.append(s / n[:, None].to(s.dtype))
        offset += coords.shape[0]
    coords = torch.cat(rows).to(device)
    keys = pack_keys(coords)
    cset = CoordinateSet(
        coords,
        1,
        len(clouds),
        _keys_sorted=(keys, torch.arange(keys.numel(), device=device)),
        _validate=False,
    )
    if feats is None:
        f = torch.ones(len(cset), 1, dtype=torch.float32, device=device)
    else:
        f = torch.cat(feat_rows).to(device)
    return SparseTensor(cset, f), inverses
