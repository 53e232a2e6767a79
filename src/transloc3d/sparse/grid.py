"""The grid builder of kernel maps: neighbour look-ups as array indexing, with no search.

A dense table numbers the occupied (batch, x, y) columns of the input set; each numbered column
owns a z row of a cell array that holds the input row of every voxel. Finding the input at an
offset of an output voxel is then two array reads. The tables stay small because only occupied
columns get a z row, and are used whenever they fit :data:`GRID_BUDGET`; the maps of several
kernels on one set share one grid (:func:`shared_grid`). Same maps as
:func:`~transloc3d.sparse.search.build_search`, for any set whose tables fit.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch

from transloc3d.errors import InputError
from transloc3d.sparse.coords import CoordinateSet
from transloc3d.sparse.kernel_map import KernelMap, kernel_axis_offsets

#: Above this many entries in the grid builder's tables the search builder is used instead.
GRID_BUDGET = 1 << 26
#: From this many look-ups on, :func:`build_grid` finds its pairs through window codes
#: (docs/engine.md, "Design notes": window codes).
CODES_FROM = 1 << 21
#: Least padding of a grid shared by the kernels on one set: 3^3 and 5^3 kernels use one grid.
SHARED_PAD = 2


@dataclass(frozen=True, slots=True)
class GridKey:
    """Cache key, on the input set, of the grid shared by the submanifold maps of that set:
    its unit (the input stride) and padding."""

    unit: int
    pad: int


@dataclass
class _Cells:
    """What the copies of one grid made for different kernels share, made on first use: the
    input row of every cell, and the window codes per (kernel size, dilation)."""

    rows: torch.Tensor | None = None
    codes: dict[tuple[int, int], torch.Tensor] = field(default_factory=dict)


def _grid_extent(src: CoordinateSet, dst: CoordinateSet, unit: int, pad: int):
    """The lowest corner of both sets, floored to ``unit``, and the grid's extent along each
    axis in units, ``pad`` units of padding on both sides included."""
    lo = torch.minimum(src.coords[:, 1:].amin(0), dst.coords[:, 1:].amin(0)).to(torch.int64)
    hi = torch.maximum(src.coords[:, 1:].amax(0), dst.coords[:, 1:].amax(0)).to(torch.int64)
    lo = torch.div(lo, unit, rounding_mode="floor") * unit
    ext = torch.div(hi - lo, unit, rounding_mode="floor") + 1 + 2 * pad
    return lo, [int(e) for e in ext]


class Grid:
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
    def make(cls, src: CoordinateSet, dst: CoordinateSet, pad: int, unit: int) -> Grid | None:
        """The tables of ``src`` and ``dst`` in units of ``unit`` (the input stride), with room
        for offsets of up to ``pad`` units; ``None`` when a table would exceed
        :data:`GRID_BUDGET` entries."""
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
        g._shared = _Cells()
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
        """The padding, in units, that a k^3 kernel of ``dilation`` needs."""
        axis = kernel_axis_offsets(k)
        return max(abs(axis[0]), abs(axis[-1])) * dilation

    def for_kernel(self, k: int, dilation: int) -> Grid:
        """These tables (shared, not copied) set up for look-ups of a k^3 kernel of
        ``dilation``; raises ``InputError`` when the kernel needs more padding."""
        if self.pad_of(k, dilation) > self.pad:
            raise InputError(f"a {k}^3 kernel of dilation {dilation} needs more grid padding")
        g = copy.copy(self)
        g.k, g.dilation, g.axis = k, dilation, kernel_axis_offsets(k)
        g.dz = self.dz0 + g.axis[0] * dilation
        return g

    def cells_of_rows(self) -> torch.Tensor:
        """(n_cells,) int32 input row of every cell, or -1 (made once, shared)."""
        if self._shared.rows is None:
            rows = torch.full((self.n_cells,), -1, dtype=torch.int32, device=self.dcol.device)
            rows[self.slots] = torch.arange(len(self.slots), dtype=torch.int32, device=rows.device)
            self._shared.rows = rows
        return self._shared.rows

    def starts(self, xy: list[int], out_major: bool = False) -> torch.Tensor:
        """(n_xy, n_out) (or (n_out, n_xy)) int32 first cells of the z windows of every output
        voxel in the (x, y) column offsets ``xy`` (index ``x * k + y`` of the kernel's
        offsets)."""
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
        One gather per z offset from a shifted view of the cells, not a transposing copy of the
        windows (docs/engine.md, "Design notes": look-ups by z)."""
        starts = self.starts(xy).view(-1)
        cells = self.cells_of_rows()
        out = torch.empty(self.k, len(xy), self.n_out, dtype=cells.dtype, device=cells.device)
        for j in range(self.k):
            torch.index_select(cells[j * self.dilation :], 0, starts, out=out[j].view(-1))
        return out

    def window_codes(self) -> torch.Tensor:
        """(n_cells,) uint8 occupancy of every z window: bit j is set where cell
        s + j * dilation holds an input voxel (made once per kernel, shared)."""
        key = (self.k, self.dilation)
        if key not in self._shared.codes:
            occ = (self.cells_of_rows() >= 0).to(torch.uint8)
            codes = occ.clone()
            for j in range(1, self.k):
                shift = j * self.dilation
                codes[:-shift].bitwise_or_(occ[shift:].bitwise_left_shift(j))
            self._shared.codes[key] = codes
        return self._shared.codes[key]

    def hits_by_z(self, xy: list[int]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """For every z offset j: (positions q = c * n_out + o, input rows) of the look-ups of
        output o in column offset xy[c] that find a voxel, q ascending. The pairs of
        :meth:`lookup_by_z`, found through :meth:`window_codes`: one byte gathered per window
        instead of k rows, and the windows that hold no voxel dropped before the per-offset
        scans (more operations on fewer entries, see :data:`CODES_FROM`)."""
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


def shared_grid(src, dst, kernel_size: int, dilation: int, unit: int) -> Grid | None:
    """The grid tables of ``src`` and ``dst`` set up for a kernel (``None`` beyond
    :data:`GRID_BUDGET`). When ``dst`` is ``src`` (submanifold maps) the tables are cached on
    ``src`` under a :class:`GridKey`, with at least :data:`SHARED_PAD` of padding, so that the
    ARF's 3^3 and 5^3 maps on one set build one grid."""
    pad = Grid.pad_of(kernel_size, dilation)
    if src is not dst:
        grid = Grid.make(src, dst, pad, unit)
    else:
        pad = max(pad, SHARED_PAD)
        key = GridKey(unit, pad)
        if key not in src.cache:
            src.cache[key] = Grid.make(src, dst, pad, unit)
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
    up (default: all). Every group's outputs ascend; the pairs are those of
    :func:`~transloc3d.sparse.search.build_search`.
    """
    grid = shared_grid(src, dst, kernel_size, dilation, unit)
    if grid is None:
        return None
    k = kernel_size
    n_out = len(dst)
    rows = list(range(k**3)) if weight_rows is None else sorted(weight_rows)
    wanted = set(rows)
    # The (x, y) column offsets that hold a wanted row; each yields k rows, one per z offset.
    xy_all = sorted({w // k for w in rows})
    # Window codes scan fewer entries with more operations per z offset: they pay from
    # CODES_FROM look-ups on (docs/engine.md, "Design notes": window codes).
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


def _hits_by_table(grid: Grid, xy: list[int]):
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


def _hits_by_codes(grid: Grid, xy: list[int]):
    """:func:`_hits_by_table` through the grid's window codes (:meth:`Grid.hits_by_z`)."""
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
