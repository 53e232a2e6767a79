"""The kernel maps of convolutions, built once per coordinate set and cached on it.

:func:`submanifold_map`, :func:`strided_map` and :func:`transposed_map` give the map of each
kind of convolution, :func:`submanifold_table` the dense table of a stride-1 odd kernel. Each
caches its result in the input set's ``cache`` under a typed key (:class:`MapKey`,
:class:`TableKey`, :class:`TransposedKey`), so that every layer on the same voxels reuses it.

Stride-1 odd kernels only look up the offsets before the centre: voxel i sees j through offset
d exactly when j sees i through -d, so the other half is the same pairs swapped. And a
narrower stride-1 odd kernel takes its map from a cached wider one on the same set, whose
offsets include its own, with no look-up at all.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch

from transloc3d.sparse.coords import (
    AXIS_BITS,
    COORD_BIAS,
    CoordinateSet,
    is_power_of_two,
    pack_keys,
)
from transloc3d.sparse.grid import build_grid, shared_grid
from transloc3d.sparse.kernel_map import KernelMap, kernel_offsets
from transloc3d.sparse.neighbors import GridNeighborTable, NeighborTable
from transloc3d.sparse.search import build_search
from transloc3d.sparse.sorting import stable_argsort


@dataclass(frozen=True, slots=True)
class MapKey:
    """Cache key, on the input set, of the map of a convolution with output on that set
    (``stride`` 1) or on its downsampled set."""

    kernel_size: int
    stride: int
    dilation: int


@dataclass(frozen=True, slots=True)
class TableKey:
    """Cache key, on the set, of the :class:`NeighborTable` of a stride-1 odd kernel."""

    kernel_size: int
    dilation: int


@dataclass(frozen=True, slots=True)
class TransposedKey:
    """Cache key, on the coarse set, of a transposed convolution's map onto the finer set
    whose ``id`` is ``fine``; the cached entry holds that set weakly, to tell it from a later
    set that reuses the id."""

    fine: int
    kernel_size: int
    stride: int
    dilation: int


def submanifold_table(cset: CoordinateSet, kernel_size: int, dilation: int) -> NeighborTable:
    """:class:`NeighborTable` of a stride-1 odd kernel on ``cset``: a
    :class:`GridNeighborTable` straight from the grid, or the table of
    :func:`submanifold_map` when the grid does not fit. Cached on ``cset``."""
    key = TableKey(kernel_size, dilation)
    if key not in cset.cache:
        grid = shared_grid(cset, cset, kernel_size, dilation, cset.stride)
        if grid is None:
            kmap = submanifold_map(cset, kernel_size, dilation)
            table = kmap.neighbor_table(kernel_size**3, cset.device)
        else:
            table = GridNeighborTable(grid)
        cset.cache[key] = table
    return cset.cache[key]


def _map(src, dst, kernel_size, dilation, weight_rows=None) -> KernelMap:
    """The map from the grid builder, or from the search builder where the grid does not fit."""
    kmap = build_grid(src, dst, kernel_size, dilation, src.stride, weight_rows)
    if kmap is None:
        kmap = build_search(
            src, dst, kernel_size, dilation, dilation * src.stride, weight_rows=weight_rows
        )
    return kmap


def submanifold_map(cset: CoordinateSet, kernel_size: int, dilation: int) -> KernelMap:
    """Map of a stride-1 convolution with output on the input's voxels. Cached on ``cset``.

    Odd kernels give a map with ``identity`` the centre's weight row and ``couples``: each
    offset before the centre next to its mirror, with the same pairs swapped. A 1^3 kernel's
    map is the identity alone."""
    key = MapKey(kernel_size, 1, dilation)
    if key not in cset.cache:
        if kernel_size == 1:
            # A 1^3 kernel is one GEMM on the voxels: no look-up at all.
            kmap = KernelMap([], len(cset), len(cset), identity=0)
        elif kernel_size % 2 == 1 and (wider := _cached_wider_map(cset, kernel_size, dilation)):
            kmap = _inner_map(*wider, kernel_size, dilation)
        elif kernel_size % 2 == 1:
            kv = kernel_size**3
            half = _map(cset, cset, kernel_size, dilation, list(range(kv // 2)))
            # Offset -d has weight row kv-1-k and the same pairs as d, swapped: each offset
            # and its mirror make a couple of equal size.
            weights = [v for w, _, _ in half.pairs for v in (w, kv - 1 - w)]
            sizes = [i.numel() for _, i, _ in half.pairs for _ in (0, 1)]
            none = torch.empty(0, dtype=torch.int64, device=cset.device)
            rows_in = torch.cat([none, *(t for _, i, o in half.pairs for t in (i, o))])
            rows_out = torch.cat([none, *(t for _, i, o in half.pairs for t in (o, i))])
            kmap = KernelMap.from_flat(
                weights, rows_in, rows_out, sizes, len(cset), len(cset), kv // 2, couples=True
            )
        else:
            kmap = _map(cset, cset, kernel_size, dilation)
        cset.cache[key] = kmap
    return cset.cache[key]


def _cached_wider_map(cset: CoordinateSet, kernel_size: int, dilation: int):
    """(map, kernel size, dilation) of a cached stride-1 odd-kernel map on ``cset`` whose offsets
    include every offset of ``kernel_size`` at ``dilation`` (the smallest such), or None."""
    reach = (kernel_size - 1) // 2 * dilation
    best = None
    for key, kmap in cset.cache.items():
        if not isinstance(key, MapKey) or key.stride != 1:
            continue
        k, d = key.kernel_size, key.dilation
        if k % 2 and k > 1 and dilation % d == 0 and (k - 1) // 2 * d >= reach:
            if (k, d) != (kernel_size, dilation) and (best is None or k < best[1]):
                best = (kmap, k, d)
    return best


def _inner_map(
    wide: KernelMap, wide_kernel: int, wide_dilation: int, kernel_size: int, dilation: int
) -> KernelMap:
    """The map of a smaller kernel taken from a wider one on the same voxels: its offsets are
    a subset of the wider kernel's, with the same pairs in the same order (lexicographic order
    puts an offset before the centre in both kernels alike, so couples stay couples). Building
    the ARF's 3^3 map from its 5^3 map this way skips every look-up."""
    offsets = kernel_offsets(wide_kernel).tolist()
    half, step = (kernel_size - 1) // 2, dilation // wide_dilation
    rows_in, rows_out, starts = wide.flat
    weights, sizes, spans = [], [], []
    for g in range(0, len(wide.pairs), 2):
        o = offsets[wide.pairs[g][0]]
        if any(c % step or abs(c // step) > half for c in o):
            continue
        w = sum((c // step + half) * kernel_size ** (2 - a) for a, c in enumerate(o))
        weights += [w, kernel_size**3 - 1 - w]
        sizes += [starts[g + 1] - starts[g], starts[g + 2] - starts[g + 1]]
        spans.append((starts[g], starts[g + 2]))
    return KernelMap.from_flat(
        weights,
        torch.cat([rows_in[:0], *(rows_in[a:b] for a, b in spans)]),
        torch.cat([rows_out[:0], *(rows_out[a:b] for a, b in spans)]),
        sizes,
        wide.n_in,
        wide.n_out,
        kernel_size**3 // 2,
        couples=True,
    )


def strided_map(
    cset: CoordinateSet, kernel_size: int, stride: int, dilation: int
) -> tuple[CoordinateSet, KernelMap]:
    """Output set (stride ``cset.stride * stride``, :meth:`CoordinateSet.downsample`) and map
    of a strided convolution. Cached on ``cset``."""
    key = MapKey(kernel_size, stride, dilation)
    if key not in cset.cache:
        out, parent_row = cset.downsample(stride)
        if _is_block(kernel_size, stride, dilation):
            kmap = _block_map(cset, out, parent_row, kernel_size)
        else:
            kmap = _map(cset, out, kernel_size, dilation)
        cset.cache[key] = (out, kmap)
    return cset.cache[key]


def _is_block(kernel_size: int, stride: int, dilation: int) -> bool:
    """Whether every input voxel feeds exactly one output: an even kernel (offsets 0..k-1) as
    wide as the stride. An odd kernel is centred, so even at k == stride it is not a block."""
    return kernel_size == stride and dilation == 1 and kernel_size % 2 == 0


def _block_map(src: CoordinateSet, dst: CoordinateSet, parent_row: torch.Tensor, k: int):
    """Kernel == stride: every input voxel feeds exactly one output, through offset
    (c - parent) / input_stride; no search needed."""
    s = src.stride
    if is_power_of_two(k) and is_power_of_two(s) and s * k <= COORD_BIAS:
        # The offset along an axis is bits log2(s).. of the axis field (its bias is a multiple
        # of s * k): read straight off the packed keys, no division.
        keys, low, m = pack_keys(src.coords), s.bit_length() - 1, k - 1
        gid = (keys >> (2 * AXIS_BITS + low)) & m
        gid = gid.mul_(k).add_((keys >> (AXIS_BITS + low)) & m)
        gid = gid.mul_(k).add_((keys >> low) & m)
    else:
        rel = torch.div(
            src.coords[:, 1:].to(torch.int64) - dst.coords[parent_row, 1:].to(torch.int64),
            s,
            rounding_mode="floor",
        )
        gid = (rel[:, 0] * k + rel[:, 1]) * k + rel[:, 2]
    order = stable_argsort(gid, k**3)
    counts = torch.bincount(gid, minlength=k**3).tolist()
    return KernelMap.from_flat(
        list(range(k**3)), order, parent_row[order], counts, len(src), len(dst)
    )


def transposed_map(
    coarse: CoordinateSet, fine: CoordinateSet, kernel_size: int, stride: int, dilation: int
) -> KernelMap:
    """Map of a transposed convolution from ``coarse`` back onto ``fine`` (its finer set):
    output voxel f gathers coarse voxel f - offset * fine.stride * dilation. Cached on coarse."""
    # Keyed by the id of ``fine`` and holding it weakly (a strong reference would close a cycle
    # with fine's cache): a dead entry's id may belong to a new set, so the set is checked.
    key = TransposedKey(id(fine), kernel_size, stride, dilation)
    cached = coarse.cache.get(key)
    if cached is None or cached[0]() is not fine:
        if _is_block(kernel_size, stride, dilation) and coarse.parent is fine:
            _, kmap = strided_map(fine, kernel_size, stride, dilation)
            kmap = kmap.transposed()
        else:
            kmap = build_search(
                coarse, fine, kernel_size, dilation, dilation * fine.stride, transposed=True
            )
        coarse.cache[key] = (weakref.ref(fine), kmap)
    return coarse.cache[key][1]
