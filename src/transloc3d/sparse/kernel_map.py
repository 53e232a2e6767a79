"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

A kernel map lists (input row, output row) pairs grouped by kernel offset, each group tagged with
the row of the weight it uses. Convolutions then run one gather and one GEMM per group and sum
the products per output row. A :class:`NeighborTable` holds the same map densely, for im2col.

Two builders give identical maps:

* ``grid``: a dense table of the occupied (batch, x, y) columns plus a column-by-z grid of voxel
  rows. Every look-up is then an array index, with no search; the tables stay small because only
  occupied columns get a z row. Used whenever they fit in a memory budget; the maps of several
  kernels on one set share one grid.
* ``search``: binary search of the packed keys (``torch.searchsorted``), for any coordinate range.

Stride-1 odd kernels on one set only look up the offsets before the centre: voxel i sees j
through offset d exactly when j sees i through -d, so the other half is the same pairs swapped.
"""

from __future__ import annotations

import copy
import itertools
import weakref
from dataclasses import dataclass, field

import numpy as np
import torch

from transloc3d.errors import InputError
from transloc3d.sparse.coords import (
    AXIS_BITS,
    COORD_BIAS,
    CoordinateSet,
    is_power_of_two,
    offset_key,
    pack_keys,
)

#: Small couples multiplied per batched GEMM step (see :meth:`KernelMap.schedule`).
COUPLES_PER_STEP = 4

#: Above this many entries in the grid builder's tables the search builder is used instead.
GRID_BUDGET = 1 << 26
#: From this many look-ups on, :func:`build_grid` finds its pairs through window codes.
CODES_FROM = 1 << 21


def kernel_axis_offsets(kernel_size: int) -> list[int]:
    """Offsets along one axis, in input-voxel units before dilation (MinkowskiEngine's region):
    centred for odd kernels, 0..k-1 for even ones (the 2^3 block of a stride-2 conv)."""
    lo = -((kernel_size - 1) // 2) if kernel_size % 2 else 0
    return list(range(lo, lo + kernel_size))


#: Below this many elements a stable int16 argsort on CPU goes through numpy (see
#: :func:`stable_argsort`).
NUMPY_SORT_BELOW = 1 << 16


def stable_argsort(rows: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Stable argsort of int64 ``rows`` whose values lie in [0, ``n_rows``), as int64.

    PyTorch sorts integers by radix, so its cost follows the key's width (measured on CPU:
    int16 keys sort 1.7x faster than int32, int32 2x faster than int64): the keys are the
    narrowest integers that hold ``n_rows`` values. Below about 2^15 elements, though, its CPU
    sort is a comparison sort (0.77 ms for 30k int16 keys, against 0.42 ms for 100k), while
    numpy's stable sort of int16 is a radix sort at every size (0.14 ms for 30k): small sorts,
    the plans of every batch-1 map, go through numpy."""
    if n_rows <= 1 << 16:
        keys = (rows - (1 << 15)).to(torch.int16)
        if keys.device.type == "cpu" and keys.numel() < NUMPY_SORT_BELOW:
            return torch.from_numpy(np.argsort(keys.numpy(), kind="stable"))
    else:
        keys = rows.to(torch.int32) if n_rows <= 1 << 31 else rows
    return torch.argsort(keys, stable=True)


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """(k^3, 3) int64 offsets in the weight's order: x slowest, z fastest."""
    axis = kernel_axis_offsets(kernel_size)
    return torch.tensor(list(itertools.product(axis, axis, axis)), dtype=torch.int64)


@dataclass(frozen=True)
class Run:
    """Steps of a convolution whose products share one buffer and one segment sum
    (:meth:`KernelMap.schedule`). ``steps``: (weight key, matrices m, first buffer row a, rows
    per matrix r, whether it is the key's first piece, input rows, output rows); a step's
    m * r products fill buffer rows [a, a + m * r), matrix by matrix, and its rows are those
    of ``rows_in`` / ``rows_out`` there: the input and output row of every buffer row.
    A step of several small couples (``batch`` in :meth:`KernelMap.schedule`) has as key the
    int64 tensor of its couples and pads each matrix to r rows: padding rows gather input row
    0 and have output row ``n_out``, outside the plan. ``order`` / ``offsets``: the
    segment-sum plan over the rows of the schedule's side, as ``embedding_bag`` takes it
    (``None`` without a side)."""

    steps: list[tuple[int | torch.Tensor, int, int, int, bool, torch.Tensor, torch.Tensor]]
    rows_in: torch.Tensor
    rows_out: torch.Tensor
    order: torch.Tensor | None
    offsets: torch.Tensor | None

    @property
    def size(self) -> int:
        return self.rows_in.numel()


@dataclass
class KernelMap:
    """Pairs of a convolution, grouped by kernel offset.

    ``pairs`` holds one (weight row, input rows, output rows) triple per non-empty offset; the
    output rows of a group are distinct. ``identity`` is the weight row of an offset whose pairs
    are exactly (i, i) for every row (the centre of a stride-1 odd kernel); those pairs are not
    stored, so the convolution applies one dense GEMM to them.

    ``couples``: the groups come in adjacent couples of equal size (an offset and its mirror,
    as in every stride-1 odd kernel map), and the engine runs each couple as one batched GEMM
    of two matrices (``torch.bmm``), one per thread instead of two threads splitting each GEMM:
    measured 8-12 % faster forward and 13-14 % faster backward passes on CPU.

    Maps made by :meth:`from_flat` hold all input rows (and all output rows) in one tensor whose
    consecutive slices are the groups: the rows of a couple or of a run of groups are then
    views, not concatenated copies.
    """

    pairs: list[tuple[int, torch.Tensor, torch.Tensor]]
    n_in: int
    n_out: int
    identity: int | None = None
    couples: bool = False
    max_group: int = field(init=False)
    _schedules: dict = field(init=False, default_factory=dict, repr=False)
    _rows: dict = field(init=False, default_factory=dict, repr=False)
    _transposed: KernelMap | None = field(init=False, default=None, repr=False)
    _origin: weakref.ref[KernelMap] | None = field(init=False, default=None, repr=False)
    _table: NeighborTable | None = field(init=False, default=None, repr=False)
    #: (input rows, output rows, first pair of every group and the end), set by from_flat.
    _flat: tuple[torch.Tensor, torch.Tensor, list[int]] | None = field(
        init=False, default=None, repr=False
    )

    @classmethod
    def from_flat(
        cls,
        weight_rows: list[int],
        rows_in: torch.Tensor,
        rows_out: torch.Tensor,
        sizes: list[int],
        n_in: int,
        n_out: int,
        identity: int | None = None,
        couples: bool = False,
    ) -> KernelMap:
        """A map whose group g has weight row ``weight_rows[g]`` and the next ``sizes[g]``
        entries of ``rows_in`` / ``rows_out`` (int64, one pair per position), in order."""
        if len(weight_rows) != len(sizes) or sum(sizes) != rows_in.numel():
            raise InputError("weight_rows and sizes must describe every pair of rows_in once")
        if rows_out.shape != rows_in.shape:
            raise InputError("rows_in and rows_out must hold one entry per pair")
        ins, outs = torch.split(rows_in, sizes), torch.split(rows_out, sizes)
        kmap = cls(list(zip(weight_rows, ins, outs, strict=True)), n_in, n_out, identity, couples)
        # Empty groups are dropped: the kept ones still tile the flat tensors without gaps.
        starts = [0]
        for _, i, _ in kmap.pairs:
            starts.append(starts[-1] + i.numel())
        kmap._flat = (rows_in, rows_out, starts)
        return kmap

    def _rows_of(self, side: int, a: int, b: int) -> torch.Tensor:
        """The rows of ``side`` (1: inputs, 2: outputs) of groups a..b, concatenated."""
        if self._flat is not None:
            starts = self._flat[2]
            return self._flat[side - 1][starts[a] : starts[b]]
        return torch.cat([self.pairs[g][side] for g in range(a, b)])

    def __post_init__(self):
        if self.couples:
            if len(self.pairs) % 2 or any(
                a[1].numel() != b[1].numel() for a, b in zip(self.pairs[::2], self.pairs[1::2])
            ):
                raise InputError("couples=True needs adjacent groups of equal size")
        # Members of a couple are empty together, so couples stay adjacent.
        self.pairs = [p for p in self.pairs if p[1].numel() > 0]
        self.max_group = max((p[1].numel() for p in self.pairs), default=0)

    @property
    def weight_rows(self) -> torch.Tensor:
        """(groups,) int64 weight row of every group, in order (cached)."""
        if "weights" not in self._rows:
            device = self.pairs[0][1].device if self.pairs else None
            self._rows["weights"] = torch.tensor(
                [p[0] for p in self.pairs], dtype=torch.int64, device=device
            )
        return self._rows["weights"]

    def schedule(self, side: int, limit: int, piece: int, batch: int = 0) -> list[Run]:
        """The GEMM steps of a convolution over this map, in runs that share a product buffer
        of at most ``limit`` rows (or one step), each run with the plan of a segment sum over
        the rows of ``side`` (1: inputs, 2: outputs; 0: no plan). A step multiplies at most
        about ``piece`` rows of a group, or of each group of a couple (one batched GEMM of two
        matrices, the first group's rows then the second's), so that its gathered rows and its
        products stay in a core's L2 cache: groups of 2 * ``piece`` rows or more are split into
        equal pieces (of ``piece`` to 2 * ``piece`` rows). Cached.

        Why pieces: a batch of 32 submaps has offsets of 14k pairs, whose gathered rows
        (3.6 MB at 64 channels) spill to L3 between the gather and the GEMM; pieces of 2048 rows
        made the 64-channel k5 forward 5-17 % and forward + backward 14-15 % faster there
        (minima, side by side), and change nothing in groups that fit one piece. Why the plan:
        summing each row's products with one ``embedding_bag`` reads every product once and
        writes every row once, about 2.5x faster on CPU than ``scatter_add_`` / ``index_add_``,
        which read-modify-write the destination row for every pair.

        ``batch``: couples of at most that many rows per group are multiplied
        :data:`COUPLES_PER_STEP` at a time, by size, as one batched GEMM of matrices padded to
        the largest (for sums over the outputs only: padding rows are no pairs). Why: a batch-1
        5^3 map has 62 couples of about 230 rows, and a GEMM call of two such matrices runs
        far below the peak; four couples per call made its GEMMs 1.3 -> 0.9 ms."""
        key = (side, limit, piece, batch)
        if key not in self._schedules:
            self._schedules[key] = self._schedule(side, limit, max(1, piece), batch)
        return self._schedules[key]

    def _schedule(self, side: int, limit: int, piece: int, batch: int = 0) -> list[Run]:
        unit = 2 if self.couples else 1
        if not self.couples or side != 2:
            batch = 0  # padded rows: harmless only where nothing but the output plan reads them
        # Every step: (key, matrices, first row of each matrix in its group, rows per matrix);
        # batched steps: (couple ids, matrices, groups, rows per matrix).
        steps, small = [], []
        for u, g in enumerate(range(0, len(self.pairs), unit)):
            size = self.pairs[g][1].numel()
            if size <= batch:
                small.append((size, u, g))
                continue
            key = u if self.couples else self.pairs[g][0]
            # Equal pieces of piece..2 * piece rows: no group is split below twice the size,
            # and no piece is a small remainder.
            step = -(-size // max(1, size // piece))
            steps += [(key, unit, g, p0, min(step, size - p0)) for p0 in range(0, size, step)]
        small.sort()
        for c0 in range(0, len(small), COUPLES_PER_STEP):
            chunk = small[c0 : c0 + COUPLES_PER_STEP]
            ids = torch.tensor([u for _, u, _ in chunk], device=self.pairs[0][1].device)
            steps.append((ids, 2 * len(chunk), [g for _, _, g in chunk], None, chunk[-1][0]))
        runs, current, n = [], [], 0
        for step in steps:
            if current and n + step[1] * step[4] > limit:
                runs.append(current)
                current, n = [], 0
            current.append(step)
            n += step[1] * step[4]
        if current:
            runs.append(current)
        n_rows = self.n_in if side == 1 else self.n_out
        out = []
        for run in runs:
            rows_in, rows_out = self._run_rows(run)
            order = offsets = None
            if side:
                rows = rows_in if side == 1 else rows_out
                # Padding rows (output n_rows) sort last and are left out of the plan.
                padded = any(p0 is None for _, _, _, p0, _ in run)
                order = stable_argsort(rows, n_rows + padded)
                counts = torch.bincount(rows, minlength=n_rows + padded)[:n_rows]
                offsets = torch.cumsum(counts, 0) - counts
                if padded:
                    order = order[: int(counts.sum())]
            starts = itertools.accumulate((m * r for _, m, _, _, r in run), initial=0)
            # Each step's rows as views made once, not sliced on every call.
            steps = [
                (key, m, a, r, not p0, rows_in[a : a + m * r], rows_out[a : a + m * r])
                for (key, m, _, p0, r), a in zip(run, starts)
            ]
            out.append(Run(steps, rows_in, rows_out, order, offsets))
        return out

    def _run_rows(self, run) -> tuple[torch.Tensor, torch.Tensor]:
        """Input and output rows of a run's products, in buffer order: views of the flat rows
        when the run's steps are whole groups one after the other, else a copy."""
        first, last = run[0], run[-1]
        whole = all(p0 == 0 and r == self.pairs[g][1].numel() for _, _, g, p0, r in run)
        # Batched small couples leave gaps between the other steps' groups.
        whole = whole and all(b[2] == a[2] + a[1] for a, b in zip(run, run[1:], strict=False))
        if whole:
            return self._rows_of(1, first[2], last[2] + last[1]), self._rows_of(
                2, first[2], last[2] + last[1]
            )
        parts = []
        for _, m, g, p0, r in run:
            if p0 is not None:
                parts += [
                    (self.pairs[g + i][1][p0 : p0 + r], self.pairs[g + i][2][p0 : p0 + r])
                    for i in range(m)
                ]
                continue
            for c in g:  # a batched step: each group padded to r rows
                for i in (c, c + 1):
                    rows_in, rows_out = self.pairs[i][1:]
                    pad = r - rows_in.numel()
                    parts.append((rows_in, rows_out))
                    if pad:
                        parts.append(
                            (rows_in.new_zeros(pad), rows_out.new_full((pad,), self.n_out))
                        )
        return torch.cat([a for a, _ in parts]), torch.cat([b for _, b in parts])

    @property
    def num_pairs(self) -> int:
        """Number of (input, output) pairs, the identity ones included."""
        stored = sum(p[1].numel() for p in self.pairs)
        return stored + (self.n_out if self.identity is not None else 0)

    def groups(self):
        """Iterate over (weight row, input rows, output rows)."""
        return iter(self.pairs)

    def neighbor_table(self, kernel_volume: int, device: torch.device) -> NeighborTable:
        """The same map as a dense :class:`NeighborTable` of ``kernel_volume`` weight rows on
        ``device`` (for the columns evaluation). Cached."""
        if self._table is None or self._table.kernel_volume != kernel_volume:
            table = torch.full((self.n_out, kernel_volume), -1, dtype=torch.int32, device=device)
            if self.identity is not None:
                table[:, self.identity] = torch.arange(self.n_out, dtype=torch.int32, device=device)
            for w, rows_in, rows_out in self.pairs:
                table[rows_out, w] = rows_in.to(torch.int32)
            self._table = NeighborTable(table, self.n_in)
        return self._table

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (for transposed convolutions and input
        gradients). Cached."""
        origin = None if self._origin is None else self._origin()
        if origin is not None:
            return origin
        if self._transposed is None:
            if self._flat is not None:
                rows_in, rows_out, starts = self._flat
                t = KernelMap.from_flat(
                    [w for w, _, _ in self.pairs],
                    rows_out,
                    rows_in,
                    [b - a for a, b in zip(starts, starts[1:])],
                    self.n_out,
                    self.n_in,
                    self.identity,
                    self.couples,
                )
            else:
                t = KernelMap(
                    [(w, o, i) for w, i, o in self.pairs],
                    self.n_out,
                    self.n_in,
                    self.identity,
                    self.couples,
                )
            # The way back is weak: two maps holding each other would be a cycle that only
            # the garbage collector frees.
            t._origin = weakref.ref(self)
            self._transposed = t
        return self._transposed


class NeighborTable:
    """A kernel map in dense form: ``table[o, k]`` is the input row that output row o sees
    through weight row k, or -1. The columns (im2col) evaluation gathers straight from it.
    """

    def __init__(self, table: torch.Tensor, n_in: int):
        self.n_in = n_in
        self.n_out, self.kernel_volume = table.shape
        #: ``table + 1``, flat: the row of ``cat([zeros(1, C), x])`` to gather (0 where absent).
        self.gather_rows = (table + 1).view(-1)
        self._num_pairs: int | None = None

    @property
    def table(self) -> torch.Tensor:
        """(n_out, kernel_volume) input rows, -1 where absent."""
        return (self.gather_rows - 1).view(self.n_out, self.kernel_volume)

    @property
    def num_pairs(self) -> int:
        """Number of (input, output) pairs."""
        if self._num_pairs is None:
            self._num_pairs = int((self.table >= 0).sum())
        return self._num_pairs

    def columns(self, x: torch.Tensor) -> torch.Tensor:
        """(n_out, kernel_volume * C) im2col matrix of the (n_in, C) rows ``x`` (0 where absent)."""
        padded = torch.cat([x.new_zeros(1, x.shape[1]), x])
        cols = padded.index_select(0, self.gather_rows)
        return cols.view(self.n_out, self.kernel_volume * x.shape[1])

    def add_columns(self, cols: torch.Tensor) -> torch.Tensor:
        """The adjoint of :meth:`columns`: (n_in, C) sums of every row's entries in ``cols``."""
        c = cols.shape[1] // self.kernel_volume
        padded = cols.new_zeros(self.n_in + 1, c)
        return padded.index_add_(0, self.gather_rows, cols.reshape(-1, c))[1:]


class GridNeighborTable(NeighborTable):
    """A :class:`NeighborTable` kept as the grid's z windows: (n_out, k^2) window starts
    instead of (n_out, k^3) rows. The columns are gathered as whole k-cell windows of a cell
    array filled with the features: k times fewer, longer gathers, and no row table to build
    (for the first convolution, 1 -> 64 at full resolution, 3x faster than the row table)."""

    def __init__(self, grid: _Grid):
        self.grid = grid
        self.n_in = len(grid.slots)
        self.n_out = grid.n_out
        self.kernel_volume = grid.k**3
        self.starts = grid.starts(list(range(grid.k**2)), out_major=True).view(-1).long()
        self._num_pairs = None

    @property
    def table(self) -> torch.Tensor:
        return (
            self.grid.lookup(list(range(self.grid.k**2)))
            .permute(1, 0, 2)
            .reshape(self.n_out, self.kernel_volume)
        )

    @property
    def gather_rows(self) -> torch.Tensor:
        return (self.table + 1).view(-1)

    def _cells(self, x: torch.Tensor) -> torch.Tensor:
        cells = x.new_zeros(self.grid.n_cells, x.shape[1])
        return cells.index_copy_(0, self.grid.slots, x)

    def columns(self, x: torch.Tensor) -> torch.Tensor:
        cols = self.grid.windows(self._cells(x)).index_select(0, self.starts)
        return cols.view(self.n_out, self.kernel_volume * x.shape[1])

    def add_columns(self, cols: torch.Tensor) -> torch.Tensor:
        g = self.grid
        c = cols.shape[1] // self.kernel_volume
        cells = (self.starts[:, None] + torch.arange(g.k, device=cols.device) * g.dilation).view(-1)
        grad = cols.new_zeros(g.n_cells, c).index_add_(0, cells, cols.reshape(-1, c))
        return grad.index_select(0, g.slots)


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


class _Grid:
    """The grid builder's tables for looking up the inputs of ``dst``'s voxels in ``src``.

    ``column_table`` numbers the occupied (batch, x, y) columns of ``src``; each numbered column
    owns ``ez`` consecutive cells (one per z) of a cell array, plus one all-empty column that
    answers every look-up into an unoccupied column. ``slots`` is the cell of every input row;
    ``starts(xy)`` the first cell of every output's k-cell z window in each (x, y) column
    offset. Build with :meth:`make` (``None`` beyond :data:`GRID_BUDGET`), then pick the
    kernel with :meth:`for_kernel`: the tables only depend on the padding, so kernels that
    fit it share them.
    """

    @classmethod
    def make(cls, src: CoordinateSet, dst: CoordinateSet, pad: int, unit: int):
        lo, (ex, ey, ez) = _grid_extent(src, dst, unit, pad)
        n_batch = max(src.batch_size, dst.batch_size)
        if n_batch * ex * ey > GRID_BUDGET:
            return None

        def grid_pos(coords: torch.Tensor):
            u = torch.div(coords[:, 1:].to(torch.int64) - lo, unit, rounding_mode="floor") + pad
            return (coords[:, 0].to(torch.int64) * ex + u[:, 0]) * ey + u[:, 1], u[:, 2]

        # Occupied columns of the input, in key order: sorted keys make equal columns adjacent.
        scol, sz = grid_pos(src.coords[src.perm])
        ucols, col_id = torch.unique_consecutive(scol, return_inverse=True)
        n_cols = ucols.numel()
        if (n_cols + 1) * ez > GRID_BUDGET:
            return None
        g = cls()
        g._shared = {}  # the cell array of input rows, made by the first look-up; shared by copies
        g.pad, g.ey, g.ez = pad, ey, ez
        g.n_cells = (n_cols + 1) * ez
        g.n_out = len(dst)
        # Tables fit int32 (both are below GRID_BUDGET entries), which halves their traffic.
        g.column_table = torch.full(
            (n_batch * ex * ey,), n_cols, dtype=torch.int32, device=src.device
        )
        g.column_table[ucols] = torch.arange(n_cols, device=src.device, dtype=torch.int32)
        g.slots = torch.empty(len(src), dtype=torch.int64, device=src.device)
        g.slots[src.perm] = col_id * ez + sz
        dcol, dz = grid_pos(dst.coords)
        g.dcol = dcol.to(torch.int32)
        g.dz0 = dz.to(torch.int32)
        return g

    @staticmethod
    def pad_of(k: int, dilation: int) -> int:
        axis = kernel_axis_offsets(k)
        return max(abs(axis[0]), abs(axis[-1])) * dilation

    def for_kernel(self, k: int, dilation: int) -> _Grid:
        """These tables (shared) set up for look-ups of a k^3 kernel of ``dilation``."""
        if self.pad_of(k, dilation) > self.pad:
            raise InputError(f"a {k}^3 kernel of dilation {dilation} needs more grid padding")
        g = copy.copy(self)
        g.k, g.dilation, g.axis = k, dilation, kernel_axis_offsets(k)
        g.dz = self.dz0 + g.axis[0] * dilation
        return g

    def cells_of_rows(self) -> torch.Tensor:
        """(n_cells,) int32 input row of every cell, or -1 (made once, shared)."""
        if "rows" not in self._shared:
            rows = torch.full((self.n_cells,), -1, dtype=torch.int32, device=self.dcol.device)
            rows[self.slots] = torch.arange(len(self.slots), dtype=torch.int32, device=rows.device)
            self._shared["rows"] = rows
        return self._shared["rows"]

    def starts(self, xy: list[int], out_major: bool = False) -> torch.Tensor:
        """(n_xy, n_out) (or (n_out, n_xy)) first cells of the z windows."""
        a, k = self.axis, self.k
        steps = [(a[c // k] * self.ey + a[c % k]) * self.dilation for c in xy]
        steps = torch.tensor(steps, dtype=torch.int32, device=self.dcol.device)
        if out_major:
            return (
                self.column_table[self.dcol[:, None] + steps].mul_(self.ez).add_(self.dz[:, None])
            )
        return self.column_table[self.dcol + steps[:, None]].mul_(self.ez).add_(self.dz)

    def windows(self, cells: torch.Tensor) -> torch.Tensor:
        """View of ``cells`` (n_cells, ...) whose row s is the window cells[s + j * dilation]."""
        size = (self.n_cells - (self.k - 1) * self.dilation, self.k, *cells.shape[1:])
        inner = cells.stride()[1:]
        return cells.as_strided(size, (cells.stride(0), self.dilation * cells.stride(0), *inner))

    def lookup_by_z(self, xy: list[int]) -> torch.Tensor:
        """(k, n_xy, n_out): :meth:`lookup` laid out z offset first, as the groups of a map.
        One gather per z offset from a shifted view of the cells, instead of a transposing
        copy of the windows (measured 1.7x faster at 7k voxels, the same at 60k)."""
        starts = self.starts(xy).view(-1)
        cells = self.cells_of_rows()
        out = torch.empty(self.k, len(xy), self.n_out, dtype=cells.dtype, device=cells.device)
        for j in range(self.k):
            torch.index_select(cells[j * self.dilation :], 0, starts, out=out[j].view(-1))
        return out

    def window_codes(self) -> torch.Tensor:
        """(n_cells,) uint8 occupancy of every z window: bit j is set where cell
        s + j * dilation holds an input voxel (made once per kernel, shared)."""
        key = ("codes", self.k, self.dilation)
        if key not in self._shared:
            occ = (self.cells_of_rows() >= 0).to(torch.uint8)
            codes = occ.clone()
            for j in range(1, self.k):
                shift = j * self.dilation
                codes[:-shift].bitwise_or_(occ[shift:].bitwise_left_shift(j))
            self._shared[key] = codes
        return self._shared[key]

    def hits_by_z(self, xy: list[int]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """For every z offset j: (positions q = c * n_out + o, input rows) of the look-ups of
        output o in column offset xy[c] that find a voxel, q ascending. The pairs of
        :meth:`lookup_by_z`, found through :meth:`window_codes`: one byte gathered per window
        instead of k rows, and the windows that hold no voxel dropped before the per-offset
        scans. More operations, fewer entries: pays from a few million look-ups on
        (:data:`CODES_FROM`)."""
        starts = self.starts(xy).view(-1)
        codes = self.window_codes().index_select(0, starts)
        q = codes.nonzero().squeeze(1)
        codes, starts = codes.index_select(0, q), starts.index_select(0, q)
        cells = self.cells_of_rows()
        out = []
        for j in range(self.k):
            sel = codes.bitwise_and(1 << j).nonzero().squeeze(1)
            rows = cells.index_select(0, starts.index_select(0, sel).add_(j * self.dilation))
            out.append((q.index_select(0, sel), rows))
        return out

    def lookup(self, xy: list[int]) -> torch.Tensor:
        """(n_xy, n_out, k): the input row at every z offset of those columns, or -1."""
        found = self.windows(self.cells_of_rows()).index_select(0, self.starts(xy).view(-1))
        return found.view(len(xy), self.n_out, self.k)


#: Least padding of a grid shared by the kernels on one set: 3^3 and 5^3 kernels use one grid.
SHARED_PAD = 2


def _grid(src, dst, kernel_size: int, dilation: int, unit: int) -> _Grid | None:
    """The grid tables for a kernel, shared through ``src``'s cache when ``dst`` is ``src``
    (submanifold maps: the ARF's 3^3 and 5^3 maps on one set build one grid)."""
    pad = _Grid.pad_of(kernel_size, dilation)
    if src is not dst:
        grid = _Grid.make(src, dst, pad, unit)
    else:
        pad = max(pad, SHARED_PAD)
        key = ("grid", unit, pad)
        if key not in src.cache:
            src.cache[key] = _Grid.make(src, dst, pad, unit)
        grid = src.cache[key]
    return None if grid is None else grid.for_kernel(kernel_size, dilation)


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
    grid = _grid(src, dst, kernel_size, dilation, unit)
    if grid is None:
        return None
    k = kernel_size
    n_out = len(dst)
    rows = list(range(k**3)) if weight_rows is None else sorted(weight_rows)
    wanted = set(rows)
    # The (x, y) column offsets that hold a wanted row; each yields k rows, one per z offset.
    xy_all = sorted({w // k for w in rows})
    # Window codes (:meth:`_Grid.hits_by_z`) take about 6 more operations per z offset than one
    # scan of the whole table and scan 2-5x fewer entries. Measured (minima, side by side):
    # equal at 0.9M look-ups (the 5^3 map of 14k voxels, 4.5 ms), 19 % faster at 4M (the 5^3 map
    # of 62k voxels: 17.1 against 21.0 ms), 15 % slower at 0.2M (a 3^3 map of 14k voxels).
    codes = k <= 8 and len(xy_all) * k * n_out >= CODES_FROM
    # Look up a block of column offsets at once: few calls for small sets, temporaries that stay
    # in cache for large ones.
    block = max(1, (1 << (20 if codes else 18)) // max(n_out, 1))
    pairs = []
    for b0 in range(0, len(xy_all), block):
        xy = xy_all[b0 : b0 + block]
        found = _hits_by_codes(grid, xy) if codes else _hits_by_table(grid, xy)
        # Group (j, c) is z offset j of column offset xy[c]; its outputs ascend.
        for j, (ins, outs) in enumerate(found):
            for c, w in enumerate(v * k + j for v in xy):
                if w in wanted:
                    pairs.append((w, ins[c], outs[c]))
    return KernelMap(pairs, len(src), len(dst))


def _hits_by_table(grid: _Grid, xy: list[int]):
    """Per z offset: the (input rows, output rows) of every column offset of ``xy``, from one
    scan of the whole look-up table."""
    n_out, n_xy = grid.n_out, len(xy)
    # (k * n_xy * n_out): for every z offset, the input row each look-up finds, or -1.
    table = grid.lookup_by_z(xy).view(-1)
    q = (table >= 0).nonzero().squeeze(1)
    cuts = torch.searchsorted(q, torch.arange(n_out, table.numel(), n_out, device=q.device))
    ins = torch.tensor_split(table[q].to(torch.int64), cuts)
    outs = torch.tensor_split(q.remainder_(n_out), cuts)
    return [
        (ins[j * n_xy : (j + 1) * n_xy], outs[j * n_xy : (j + 1) * n_xy]) for j in range(grid.k)
    ]


def _hits_by_codes(grid: _Grid, xy: list[int]):
    """:func:`_hits_by_table` through the grid's window codes (:meth:`_Grid.hits_by_z`)."""
    n_out = grid.n_out
    bounds = torch.arange(n_out, len(xy) * n_out, n_out, device=grid.dcol.device)
    found = []
    for q, rows in grid.hits_by_z(xy):
        cuts = torch.searchsorted(q, bounds)
        found.append(
            (
                torch.tensor_split(rows.to(torch.int64), cuts),
                torch.tensor_split(q.remainder_(n_out), cuts),
            )
        )
    return found


def submanifold_table(cset: CoordinateSet, kernel_size: int, dilation: int) -> NeighborTable:
    """:class:`NeighborTable` of a stride-1 odd kernel on ``cset``, straight from the grid (from
    the pairs map when the grid does not fit). Cached on ``cset``."""
    key = ("table", kernel_size, dilation)
    if key not in cset.cache:
        grid = _grid(cset, cset, kernel_size, dilation, cset.stride)
        if grid is None:
            kmap = submanifold_map(cset, kernel_size, dilation)
            table = kmap.neighbor_table(kernel_size**3, cset.device)
        else:
            table = GridNeighborTable(grid)
        cset.cache[key] = table
    return cset.cache[key]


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
        if len(key) != 4 or key[0] != "kmap" or key[2] != 1:
            continue
        k, d = key[1], key[3]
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
    rows_in, rows_out, starts = wide._flat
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
    """Output set (stride ``cset.stride * stride``) and map of a strided convolution. Cached."""
    key = ("kmap", kernel_size, stride, dilation)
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
    key = ("tkmap", id(fine), kernel_size, stride, dilation)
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
