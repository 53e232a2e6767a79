"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

A kernel map lists (input row, output row) pairs grouped by kernel offset, each group tagged with
the row of the weight it uses. Convolutions then run one gather / GEMM / scatter-add per group.

Two builders give identical maps:

* ``grid``: a dense table of the occupied (batch, x, y) columns plus a column-by-z grid of voxel
  rows. Every look-up is then an array index, with no search; the tables stay small because only
  occupied columns get a z row. Used whenever they fit in a memory budget.
* ``search``: binary search of the packed keys (``torch.searchsorted``), for any coordinate range.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from transloc3d.sparse.coords import CoordinateSet, offset_key, pack_keys

# Above this many int32 entries in the grid builder's tables the search builder is used instead.
GRID_BUDGET = 1 << 26


def kernel_axis_offsets(kernel_size: int) -> list[int]:
    """Offsets along one axis, in input-voxel units before dilation (MinkowskiEngine's region):
    centred for odd kernels, 0..k-1 for even ones (the 2^3 block of a stride-2 conv)."""
    lo = -((kernel_size - 1) // 2) if kernel_size % 2 else 0
    return list(range(lo, lo + kernel_size))


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """(k^3, 3) int64 offsets in the weight's order: x slowest, z fastest."""
    axis = kernel_axis_offsets(kernel_size)
    return torch.tensor(list(itertools.product(axis, axis, axis)), dtype=torch.int64)


@dataclass
class KernelMap:
    """Pairs of a convolution, grouped by kernel offset.

    ``in_rows[ptr[g]:ptr[g+1]]`` feed ``out_rows[ptr[g]:ptr[g+1]]`` through weight row
    ``weight_index[g]``. ``identity`` is the weight row of an offset whose pairs are exactly
    (i, i) for every row (the centre of a stride-1 odd kernel); those pairs are not stored, so the
    convolution can apply one dense GEMM to them.
    """

    in_rows: torch.Tensor
    out_rows: torch.Tensor
    ptr: list[int]
    weight_index: list[int]
    n_in: int
    n_out: int
    identity: int | None = None

    @property
    def num_pairs(self) -> int:
        """Number of (input, output) pairs, the identity ones included."""
        return self.in_rows.numel() + (self.n_out if self.identity is not None else 0)

    def groups(self):
        """Yield (weight row, input rows, output rows) per stored group."""
        for g, w in enumerate(self.weight_index):
            s, e = self.ptr[g], self.ptr[g + 1]
            if e > s:
                yield w, self.in_rows[s:e], self.out_rows[s:e]

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (for transposed convolutions)."""
        return KernelMap(
            self.out_rows, self.in_rows, self.ptr, self.weight_index, self.n_out, self.n_in,
            self.identity,
        )


def _from_table(table: torch.Tensor, weight_index: list[int], n_in: int, identity: int | None):
    """Build a map from a (groups, n_out) table of input rows (-1: no pair)."""
    mask = table >= 0
    counts = mask.sum(1).tolist()
    nz = mask.nonzero()
    in_rows = table[mask].to(torch.int64)
    ptr = [0, *itertools.accumulate(counts)]
    return KernelMap(in_rows, nz[:, 1], ptr, weight_index, n_in, table.shape[1], identity)


def build_search(
    src: CoordinateSet,
    dst: CoordinateSet,
    kernel_size: int,
    dilation: int,
    step: int,
    transposed: bool = False,
) -> KernelMap:
    """Map by binary search: output voxel o gathers input voxel o + offset * step (o - ... when
    transposed). ``step`` is the input stride times the dilation, in finest units."""
    offs = kernel_offsets(kernel_size) * step
    if transposed:
        offs = -offs
    dkeys = pack_keys(dst.coords)
    table = src.lookup(dkeys[None, :] + offset_key(offs).to(dkeys.device)[:, None])
    return _from_table(table, list(range(offs.shape[0])), len(src), None)


def _grid_extent(src: CoordinateSet, dst: CoordinateSet, unit: int, pad: int):
    lo = torch.minimum(src.coords[:, 1:].amin(0), dst.coords[:, 1:].amin(0)).to(torch.int64)
    hi = torch.maximum(src.coords[:, 1:].amax(0), dst.coords[:, 1:].amax(0)).to(torch.int64)
    lo = torch.div(lo, unit, rounding_mode="floor") * unit
    ext = torch.div(hi - lo, unit, rounding_mode="floor") + 1 + 2 * pad
    return lo, [int(e) for e in ext]


def build_grid(
    src: CoordinateSet,
    dst: CoordinateSet,
    kernel_size: int,
    dilation: int,
    unit: int,
) -> KernelMap | None:
    """Map through dense column tables; ``None`` when they would exceed :data:`GRID_BUDGET`.

    ``unit`` is the input stride: grids are indexed in input-voxel units, where the kernel's
    offsets are ``kernel_axis_offsets * dilation``.
    """
    axis = kernel_axis_offsets(kernel_size)
    pad = max(abs(axis[0]), abs(axis[-1])) * dilation
    lo, (ex, ey, ez) = _grid_extent(src, dst, unit, pad)
    n_batch = max(src.batch_size, dst.batch_size)
    if n_batch * ex * ey > GRID_BUDGET:
        return None
    dev = src.device

    def grid_pos(coords: torch.Tensor):
        u = torch.div(coords[:, 1:].to(torch.int64) - lo, unit, rounding_mode="floor") + pad
        col = (coords[:, 0].to(torch.int64) * ex + u[:, 0]) * ey + u[:, 1]
        return col, u[:, 2]

    # Occupied columns of the input, in key order: sorted keys make equal columns adjacent.
    scol, sz = grid_pos(src.coords[src.perm])
    ucols, col_id = torch.unique_consecutive(scol, return_inverse=True)
    n_cols = ucols.numel()
    if (n_cols + 1) * ez > GRID_BUDGET:
        return None
    column_table = torch.full((n_batch * ex * ey,), n_cols, dtype=torch.int64, device=dev)
    column_table[ucols] = torch.arange(n_cols, device=dev)
    # One extra all-empty column (row n_cols) answers every look-up into an unoccupied column.
    zgrid = torch.full(((n_cols + 1) * ez,), -1, dtype=torch.int32, device=dev)
    zgrid[col_id * ez + sz] = src.perm.to(torch.int32)

    dcol, dz = grid_pos(dst.coords)
    axis_t = torch.tensor(axis, dtype=torch.int64, device=dev) * dilation
    dxy = (axis_t[:, None] * ey + axis_t[None, :]).reshape(-1)  # (k^2,) column steps, x major
    qcol = column_table[dcol[None, :] + dxy[:, None]]  # (k^2, n_out)
    start = qcol * ez + dz[None, :]
    k = kernel_size
    table = torch.empty(k, k * k, len(dst), dtype=torch.int32, device=dev)
    for j, oz in enumerate(axis_t.tolist()):
        torch.take(zgrid, start + oz, out=table[j])
    # table[j, xy] holds offset (x, y, z_j); weight rows run x, y slowest and z fastest.
    weight_index = [xy * k + j for j in range(k) for xy in range(k * k)]
    return _from_table(table.view(k * k * k, -1), weight_index, len(src), None)


def submanifold_map(cset: CoordinateSet, kernel_size: int, dilation: int) -> KernelMap:
    """Map of a stride-1 convolution with output on the input's voxels. Cached on ``cset``."""
    key = ("kmap", kernel_size, 1, dilation)
    if key not in cset.cache:
        kmap = build_grid(cset, cset, kernel_size, dilation, cset.stride)
        if kmap is None:
            kmap = build_search(cset, cset, kernel_size, dilation, dilation * cset.stride)
        if kernel_size % 2 == 1:
            kmap = _split_identity(kmap, kernel_size)
        cset.cache[key] = kmap
    return cset.cache[key]


def _split_identity(kmap: KernelMap, kernel_size: int) -> KernelMap:
    """Drop the centre offset's (i, i) pairs and mark it as identity."""
    centre = (kernel_size**3) // 2
    g = kmap.weight_index.index(centre)
    s, e = kmap.ptr[g], kmap.ptr[g + 1]
    keep = torch.ones(kmap.in_rows.numel(), dtype=torch.bool, device=kmap.in_rows.device)
    keep[s:e] = False
    ptr = list(kmap.ptr)
    ptr = ptr[: g + 1] + [p - (e - s) for p in ptr[g + 1 :]]
    weight_index = list(kmap.weight_index)
    return KernelMap(
        kmap.in_rows[keep], kmap.out_rows[keep], ptr, weight_index, kmap.n_in, kmap.n_out, centre
    )


def strided_map(
    cset: CoordinateSet, kernel_size: int, stride: int, dilation: int
) -> tuple[CoordinateSet, KernelMap]:
    """Output set (stride ``cset.stride * stride``) and map of a strided convolution. Cached."""
    key = ("kmap", kernel_size, stride, dilation)
    if key not in cset.cache:
        out, parent_row = cset.downsample(stride)
        if kernel_size == stride and dilation == 1:
            kmap = _block_map(cset, out, parent_row, kernel_size)
        else:
            kmap = build_grid(cset, out, kernel_size, dilation, cset.stride)
            if kmap is None:
                kmap = build_search(cset, out, kernel_size, dilation, dilation * cset.stride)
        cset.cache[key] = (out, kmap)
    return cset.cache[key]


def _block_map(src: CoordinateSet, dst: CoordinateSet, parent_row: torch.Tensor, k: int):
    """Kernel == stride: every input voxel feeds exactly one output, through offset
    (c - parent) / input_stride; no search needed."""
    rel = torch.div(
        src.coords[:, 1:].to(torch.int64) - dst.coords[parent_row, 1:].to(torch.int64),
        src.stride,
        rounding_mode="floor",
    )
    gid = (rel[:, 0] * k + rel[:, 1]) * k + rel[:, 2]
    order = torch.argsort(gid, stable=True)
    counts = torch.bincount(gid, minlength=k**3).tolist()
    ptr = [0, *itertools.accumulate(counts)]
    return KernelMap(order, parent_row[order], ptr, list(range(k**3)), len(src), len(dst))


def transposed_map(
    coarse: CoordinateSet, fine: CoordinateSet, kernel_size: int, stride: int, dilation: int
) -> KernelMap:
    """Map of a transposed convolution from ``coarse`` back onto ``fine`` (its finer set):
    output voxel f gathers coarse voxel f - offset * fine.stride * dilation. Cached on coarse."""
    # The cached value keeps ``fine`` alive, so its id cannot be reused by another set.
    key = ("tkmap", id(fine), kernel_size, stride, dilation)
    if key not in coarse.cache:
        if kernel_size == stride and dilation == 1 and coarse.parent is fine:
            _, kmap = strided_map(fine, kernel_size, stride, dilation)
            kmap = kmap.transposed()
        else:
            kmap = build_search(
                coarse, fine, kernel_size, dilation, dilation * fine.stride, transposed=True
            )
        coarse.cache[key] = (fine, kmap)
    return coarse.cache[key][1]
