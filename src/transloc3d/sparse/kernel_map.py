"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

A kernel map lists (input row, output row) pairs grouped by kernel offset, each group tagged with
the row of the weight it uses. Convolutions then run one gather / GEMM / scatter-add per group.

Two builders give identical maps:

* ``grid``: a dense table of the occupied (batch, x, y) columns plus a column-by-z grid of voxel
  rows. Every look-up is then an array index, with no search; the tables stay small because only
  occupied columns get a z row. Used whenever they fit in a memory budget.
* ``search``: binary search of the packed keys (``torch.searchsorted``), for any coordinate range.

Stride-1 odd kernels on one set only look up the offsets before the centre: voxel i sees j
through offset d exactly when j sees i through -d, so the other half is the same pairs swapped.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

from transloc3d.sparse.coords import CoordinateSet, offset_key, pack_keys

#: Above this many entries in the grid builder's tables the search builder is used instead.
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

    ``pairs`` holds one (weight row, input rows, output rows) triple per non-empty offset; the
    output rows of a group are distinct. ``identity`` is the weight row of an offset whose pairs
    are exactly (i, i) for every row (the centre of a stride-1 odd kernel); those pairs are not
    stored, so the convolution applies one dense GEMM to them.
    """

    pairs: list[tuple[int, torch.Tensor, torch.Tensor]]
    n_in: int
    n_out: int
    identity: int | None = None
    max_group: int = field(init=False)
    _chunks: dict = field(init=False, default_factory=dict, repr=False)
    _transposed: KernelMap | None = field(init=False, default=None, repr=False)

    def __post_init__(self):
        self.pairs = [p for p in self.pairs if p[1].numel() > 0]
        self.max_group = max((p[1].numel() for p in self.pairs), default=0)

    def scatter_chunks(
        self, side: int, limit: int = 1 << 16
    ) -> list[tuple[int, int, torch.Tensor]]:
        """Consecutive runs of groups holding at most ``limit`` pairs (or one group), each with
        the concatenated rows of ``side`` (1: inputs, 2: outputs) of its pairs. Scattering a
        run's results in one ``scatter_add_`` beats one ``index_add_`` per group, while a run's
        buffer stays small enough for the cache. Cached."""
        key = (side, limit)
        if key not in self._chunks:
            runs, start, n = [], 0, 0
            for g, p in enumerate(self.pairs):
                if n and n + p[1].numel() > limit:
                    runs.append((start, g))
                    start, n = g, 0
                n += p[1].numel()
            if n:
                runs.append((start, len(self.pairs)))
            self._chunks[key] = [
                (a, b, torch.cat([self.pairs[g][side] for g in range(a, b)])) for a, b in runs
            ]
        return self._chunks[key]

    @property
    def num_pairs(self) -> int:
        """Number of (input, output) pairs, the identity ones included."""
        stored = sum(p[1].numel() for p in self.pairs)
        return stored + (self.n_out if self.identity is not None else 0)

    def groups(self):
        """Iterate over (weight row, input rows, output rows)."""
        return iter(self.pairs)

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (for transposed convolutions and input
        gradients). Cached."""
        if self._transposed is None:
            t = KernelMap(
                [(w, o, i) for w, i, o in self.pairs], self.n_out, self.n_in, self.identity
            )
            t._transposed = self
            self._transposed = t
        return self._transposed


def _pairs_of_row(row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(input rows, output rows) of a look-up row holding an input row or -1 per output."""
    out = (row >= 0).nonzero().squeeze(1)
    return row[out].to(torch.int64), out


def build_search(
    src: CoordinateSet,
    dst: CoordinateSet,
    kernel_size: int,
    dilation: int,
    step: int,
    transposed: bool = False,
    weight_rows: list[int] | None = None,
) -> KernelMap:
    """Map by binary search: output voxel o gathers input voxel o + offset * step (o - ... when
    transposed). ``step`` is the input stride times the dilation, in finest units."""
    offs = kernel_offsets(kernel_size) * step
    if transposed:
        offs = -offs
    rows = range(offs.shape[0]) if weight_rows is None else weight_rows
    dkeys = pack_keys(dst.coords)
    steps = offset_key(offs).tolist()
    pairs = [(w, *_pairs_of_row(src.lookup(dkeys + steps[w]))) for w in rows]
    return KernelMap(pairs, len(src), len(dst))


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
    weight_rows: list[int] | None = None,
) -> KernelMap | None:
    """Map through dense column tables; ``None`` when they would exceed :data:`GRID_BUDGET`.

    ``unit`` is the input stride: grids are indexed in input-voxel units, where the kernel's
    offsets are ``kernel_axis_offsets * dilation``. ``weight_rows`` restricts the offsets looked
    up (default: all).
    """
    k = kernel_size
    axis = kernel_axis_offsets(k)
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
    # Tables fit int32 (both are below GRID_BUDGET entries), which halves their traffic.
    column_table = torch.full((n_batch * ex * ey,), n_cols, dtype=torch.int32, device=dev)
    column_table[ucols] = torch.arange(n_cols, device=dev, dtype=torch.int32)
    # One extra all-empty column (row n_cols) answers every look-up into an unoccupied column.
    zgrid = torch.full(((n_cols + 1) * ez,), -1, dtype=torch.int32, device=dev)
    zgrid[col_id * ez + sz] = src.perm.to(torch.int32)
    # Row s of this view is the k-voxel z window zgrid[s + j * dilation], j = 0..k-1.
    windows = zgrid.as_strided((zgrid.numel() - (k - 1) * dilation, k), (1, dilation))

    dcol, dz = grid_pos(dst.coords)
    dcol = dcol.to(torch.int32)
    dz = (dz + axis[0] * dilation).to(torch.int32)
    n_out = len(dst)
    rows = list(range(k**3)) if weight_rows is None else sorted(weight_rows)
    wanted = set(rows)
    # The (x, y) column offsets that hold a wanted row; each yields k rows, one per z offset.
    xy_all = sorted({w // k for w in rows})
    # Look up a block of column offsets at once: few calls for small sets, temporaries that stay
    # in cache (about 2^18 entries) for large ones.
    block = max(1, (1 << 18) // max(n_out, 1))
    pairs = []
    for b0 in range(0, len(xy_all), block):
        xy = xy_all[b0 : b0 + block]
        steps = [(axis[c // k] * ey + axis[c % k]) * dilation for c in xy]
        steps = torch.tensor(steps, dtype=torch.int32, device=dev)
        start = column_table[dcol[None, :] + steps[:, None]].mul_(ez).add_(dz)  # (n_xy, n_out)
        # (k, n_xy * n_out): for every z offset, the input row each look-up finds, or -1.
        table = windows.index_select(0, start.view(-1)).t().contiguous()
        flat = (table >= 0).view(-1).nonzero().squeeze(1)
        n_groups = k * len(xy)
        bounds = torch.arange(n_out, n_groups * n_out, n_out, device=dev)
        cuts = torch.searchsorted(flat, bounds)
        ins = torch.tensor_split(table.view(-1)[flat].to(torch.int64), cuts)
        outs = torch.tensor_split(flat.remainder_(n_out), cuts)
        # Group g is z offset g // n_xy of column offset xy[g % n_xy].
        for g in range(n_groups):
            w = xy[g % len(xy)] * k + g // len(xy)
            if w in wanted:
                pairs.append((w, ins[g], outs[g]))
    return KernelMap(pairs, len(src), len(dst))


def _map(src, dst, kernel_size, dilation, weight_rows=None) -> KernelMap:
    kmap = build_grid(src, dst, kernel_size, dilation, src.stride, weight_rows)
    if kmap is None:
        kmap = build_search(
            src, dst, kernel_size, dilation, dilation * src.stride, weight_rows=weight_rows
        )
    return kmap


def submanifold_map(cset: CoordinateSet, kernel_size: int, dilation: int) -> KernelMap:
    """Map of a stride-1 convolution with output on the input's voxels. Cached on ``cset``."""
    key = ("kmap", kernel_size, 1, dilation)
    if key not in cset.cache:
        if kernel_size == 1:
            # A 1^3 kernel is one GEMM on the voxels: no look-up at all.
            kmap = KernelMap([], len(cset), len(cset), identity=0)
        elif kernel_size % 2 == 1:
            kv = kernel_size**3
            half = _map(cset, cset, kernel_size, dilation, list(range(kv // 2)))
            # Offset -d has weight row kv-1-k and the same pairs as d, swapped.
            mirrored = [(kv - 1 - w, o, i) for w, i, o in half.pairs]
            kmap = KernelMap(half.pairs + mirrored, len(cset), len(cset), identity=kv // 2)
        else:
            kmap = _map(cset, cset, kernel_size, dilation)
        cset.cache[key] = kmap
    return cset.cache[key]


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
            kmap = _map(cset, out, kernel_size, dilation)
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
    ins = torch.split(order, counts)
    pairs = [(w, i, parent_row[i]) for w, i in enumerate(ins)]
    return KernelMap(pairs, len(src), len(dst))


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
