"""Per-cloud row ranges of a batch, for per-cloud GEMMs without padding."""

from __future__ import annotations

from collections.abc import Iterator

import torch

from transloc3d.sparse import SparseTensor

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


def split_clouds(x: SparseTensor, max_voxels: int) -> Iterator[SparseTensor]:
    """Consecutive groups of whole clouds of at most ``max_voxels`` voxels each (a larger cloud
    alone), as tensors of their own with batch indices from 0; row order within a cloud is kept.
    A generator, so that each group (and the kernel maps cached on it) can be freed before the
    next is made."""
    order, spans = cloud_spans(x)
    coords, feats = x.coords, x.feats
    if order is not None:
        coords, feats = coords[order], feats[order]
    groups: list[list[int]] = [[]]
    rows = 0
    for b, (s, e) in enumerate(spans):
        if groups[-1] and rows + (e - s) > max_voxels:
            groups.append([])
            rows = 0
        groups[-1].append(b)
        rows += e - s
    for g in groups:
        s, e = spans[g[0]][0], spans[g[-1]][1]
        c = coords[s:e].clone()
        c[:, 0] -= g[0]
        yield SparseTensor(c, feats[s:e], stride=x.stride, batch_size=len(g))
