"""From points to voxels: quantisation and batching of clouds."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from transloc3d.errors import InputError
from transloc3d.sparse.coords import (
    COORD_LIMIT,
    MAX_BATCH,
    CoordinateSet,
    pack_keys,
    unpack_keys,
)
from transloc3d.sparse.tensor import SparseTensor


def _check_shape(points: torch.Tensor, name: str) -> None:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be floating point (x, y, z), got {points.dtype}")
    if points.dim() != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape (n, 3), got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise InputError(f"{name} is empty: a cloud needs at least one point")


def _check_points(points: torch.Tensor, name: str) -> None:
    _check_shape(points, name)
    if not bool(torch.isfinite(points).all()):
        bad = int((~torch.isfinite(points)).any(1).sum())
        raise InputError(f"{name} has {bad} point(s) with NaN or infinite coordinates")


def quantize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxelise one cloud: ``floor(points / voxel_size)``, duplicates removed.

    Returns the unique voxel coordinates, int32 (m, 3) in lexicographic order, and for every point
    the row of its voxel, int64 (n,).
    """
    _check_points(points, "points")
    _check_voxel_size(voxel_size)
    grid = _grid_of(points.to(torch.float64), voxel_size)
    c = torch.zeros(points.shape[0], 4, dtype=torch.int64, device=points.device)
    c[:, 1:] = grid.to(torch.int64)
    keys, inverse = torch.unique(pack_keys(c), sorted=True, return_inverse=True)
    return unpack_keys(keys)[:, 1:], inverse


def _check_voxel_size(voxel_size: float) -> None:
    if not voxel_size > 0:
        raise InputError(f"voxel_size must be positive, got {voxel_size}")


def _grid_of(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """floor(points / voxel_size), checked against the hash range."""
    grid = torch.floor(points / voxel_size)
    lim = float(grid.abs().max())
    if lim > COORD_LIMIT:
        raise InputError(
            f"points reach {lim:.0f} voxels from the origin at voxel_size={voxel_size}, beyond "
            f"the hash range of {COORD_LIMIT}; use a larger voxel size or normalise the cloud"
        )
    return grid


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
        raise InputError("collate needs at least one cloud")
    if len(clouds) > MAX_BATCH + 1:
        raise InputError(f"collate takes at most {MAX_BATCH + 1} clouds, got {len(clouds)}")
    if feats is not None and len(feats) != len(clouds):
        raise InputError(f"{len(clouds)} clouds but {len(feats)} feature tensors")
    _check_voxel_size(voxel_size)
    device = clouds[0].device
    for b, pts in enumerate(clouds):
        _named(b, _check_shape, pts, "points")
        if feats is not None and feats[b].shape[0] != pts.shape[0]:
            n_f = feats[b].shape[0]
            raise InputError(f"cloud {b}: {pts.shape[0]} points but {n_f} feature rows")
    # All clouds at once: one floor, one check and one unique instead of one per cloud
    # (docs/engine.md, "Design notes": batched quantisation). Batch is the keys' top field, so
    # the sorted keys are every cloud's own sorted voxels in batch order, as quantize gives them.
    sizes = [int(p.shape[0]) for p in clouds]
    points = torch.cat([p.to(device=device, dtype=torch.float64) for p in clouds])
    try:
        if not bool(torch.isfinite(points).all()):
            raise InputError("non-finite points")
        grid = _grid_of(points, voxel_size)
    except ValueError:
        for b, pts in enumerate(clouds):  # name the cloud, with quantize's own message
            _named(b, quantize, pts, voxel_size)
        raise
    c = torch.empty(points.shape[0], 4, dtype=torch.int64, device=device)
    c[:, 0] = torch.repeat_interleave(
        torch.arange(len(clouds), device=device), torch.tensor(sizes, device=device)
    )
    c[:, 1:] = grid.to(torch.int64)
    keys, inverse = torch.unique(pack_keys(c), sorted=True, return_inverse=True)
    cset = CoordinateSet(
        unpack_keys(keys),
        1,
        len(clouds),
        _keys_sorted=(keys, torch.arange(keys.numel(), device=device)),
        _validate=False,
    )
    if feats is None:
        f = torch.ones(len(cset), 1, dtype=torch.float32, device=device)
    else:
        per_point = torch.cat([f.reshape(f.shape[0], -1).to(device) for f in feats])
        s = per_point.new_zeros(len(cset), per_point.shape[1]).index_add_(0, inverse, per_point)
        n = torch.bincount(inverse, minlength=len(cset)).clamp(min=1)
        f = s / n[:, None].to(s.dtype)
    return SparseTensor(cset, f), list(torch.split(inverse, sizes))


def _named(b: int, check, *args) -> None:
    """``check(*args)``, its error prefixed with the cloud's index."""
    try:
        check(*args)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"cloud {b}: {exc}") from None
