"""Per-cloud row ranges of a batch, for per-cloud GEMMs without padding."""

from __future__ import annotations

from collections.abc import Iterator

import torch

from transloc3d.sparse import SparseTensor
from transloc3d.sparse.coords import AXIS_BITS, CoordinateSet

_CACHE_KEY = "cloud_spans"


def cloud_spans(x: SparseTensor) -> tuple[torch.Tensor | None, list[tuple[int, int]]]:
    """A row order that makes every cloud's voxels contiguous (``None`` when they already are,
    as after :func:`~transloc3d.sparse.collate` and the engine's downsampling) and each cloud's
    (start, end) rows in that order. Cached on the tensor's coordinate set."""
    cache = x.cset.cache
    if _CACHE_KEY not in cache:
        b = x.batch_index
        order = None
        if b.numel() > 1 and bool((b[1:] < b[:-1]).any()):
            order = torch.argsort(b, stable=True)
        ends = torch.cumsum(x.batch_counts, 0).tolist()
        cache[_CACHE_KEY] = (order, list(zip([0, *ends[:-1]], ends, strict=True)))
    return cache[_CACHE_KEY]


def inverse_order(order: torch.Tensor) -> torch.Tensor:
    """The inverse of a permutation ``order``: ``out[order[i]] = i``."""
    inv = torch.empty_like(order)
    inv[order] = torch.arange(order.numel(), device=order.device)
    return inv


def segment_matmul_t(x: SparseTensor, a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(B, K, D) per-cloud products ``a_b^T v_b`` of (N, K) and (N, D) rows: one GEMM per cloud
    on contiguous rows, never an (N, K, D) intermediate."""
    order, spans = cloud_spans(x)
    if order is not None:
        a, v = a.index_select(0, order), v.index_select(0, order)
    # split (not slicing): its backward is one concatenation, while every slice's backward
    # would allocate a zero tensor of the full size.
    counts = [e - s for s, e in spans]
    return torch.stack(
        [ab.t() @ vb for ab, vb in zip(a.split(counts), v.split(counts), strict=True)]
    )


def _greedy_groups(sizes: list[int], cap: int) -> list[list[int]]:
    """Fewest consecutive groups of at most ``cap`` (a larger item alone), filled in order."""
    groups: list[list[int]] = [[]]
    rows = 0
    for b, n in enumerate(sizes):
        if groups[-1] and rows + n > cap:
            groups.append([])
            rows = 0
        groups[-1].append(b)
        rows += n
    return groups


def group_clouds(sizes: list[int], max_voxels: int) -> list[list[int]]:
    """Consecutive groups of the clouds of ``sizes`` voxels: as few as groups of at most
    ``max_voxels`` allow (a larger cloud alone), and as even as possible.

    Why even: per-cloud cost rises steeply in small groups (per-operation overhead), so two
    groups of 8 cost less than 11 + 5 (docs/models.md, Design notes)."""
    greedy = _greedy_groups(sizes, max_voxels)
    g = len(greedy)
    if g == 1:
        return greedy
    groups: list[list[int]] = []
    i, remaining = 0, sum(sizes)
    for j in range(g, 0, -1):
        target = remaining / j
        group, rows = [i], sizes[i]
        i += 1
        # Leave at least one cloud for each later group.
        while i < len(sizes) - (j - 1) and (j == 1 or rows + sizes[i] <= max_voxels):
            if j > 1 and abs(rows + sizes[i] - target) > abs(rows - target):
                break
            group.append(i)
            rows += sizes[i]
            i += 1
        groups.append(group)
        remaining -= rows
    if any(len(gr) > 1 and sum(sizes[b] for b in gr) > max_voxels for gr in groups):
        return greedy  # the last group overflowed: keep the filled-in-order groups
    return groups


def split_clouds(x: SparseTensor, max_voxels: int) -> Iterator[SparseTensor]:
    """Consecutive groups of whole clouds (:func:`group_clouds`: at most ``max_voxels`` voxels
    each, a larger cloud alone, as even as possible), as tensors of their own with batch
    indices from 0; row order within a cloud is kept. A generator, so that each group (and the
    kernel maps cached on it) can be freed before the next is made."""
    order, spans = cloud_spans(x)
    coords, feats = x.coords, x.feats
    if order is not None:
        coords, feats = coords[order], feats[order]
    cset = x.cset
    # Rows in key order (as collate and downsampling leave them): a group's keys are a slice
    # of the sorted keys, so its coordinate set needs no sort and no validation of its own.
    keyed = order is None and bool((cset.perm[1:] > cset.perm[:-1]).all())
    groups = group_clouds([e - s for s, e in spans], max_voxels)
    for g in groups:
        s, e = spans[g[0]][0], spans[g[-1]][1]
        c = coords[s:e].clone()
        c[:, 0] -= g[0]
        if not keyed:
            yield SparseTensor(c, feats[s:e], stride=x.stride, batch_size=len(g))
            continue
        keys = cset.sorted_keys[s:e] - (g[0] << (3 * AXIS_BITS))
        rows = torch.arange(e - s, device=keys.device)
        group = CoordinateSet(c, x.stride, len(g), _keys_sorted=(keys, rows), _validate=False)
        yield SparseTensor(group, feats[s:e])
