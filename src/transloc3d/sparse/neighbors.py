"""Neighbour tables: a kernel map in dense form, for the columns (im2col) evaluation."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from transloc3d.sparse.grid import Grid


class NeighborTable:
    """A kernel map in dense form: ``table[o, k]`` is the input row that output row o sees
    through weight row k, or -1.

    ``table``: int (n_out, kernel_volume); ``n_in``: the number of input rows (every entry is
    below it). :meth:`columns` and :meth:`add_columns` are adjoint linear maps between (n_in, C)
    rows and the (n_out, kernel_volume * C) im2col matrix.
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
        """Number of (input, output) pairs: the entries of :attr:`table` that are not -1."""
        if self._num_pairs is None:
            self._num_pairs = int((self.table >= 0).sum())
        return self._num_pairs

    def columns(self, x: torch.Tensor) -> torch.Tensor:
        """(n_out, kernel_volume * C) im2col matrix of the (n_in, C) rows ``x``: block k of row o
        is ``x[table[o, k]]``, 0 where absent."""
        padded = torch.cat([x.new_zeros(1, x.shape[1]), x])
        cols = padded.index_select(0, self.gather_rows)
        return cols.view(self.n_out, self.kernel_volume * x.shape[1])

    def add_columns(self, cols: torch.Tensor) -> torch.Tensor:
        """The adjoint of :meth:`columns`: (n_in, C) sums, for every input row, of the blocks of
        ``cols`` (n_out, kernel_volume * C) that :meth:`columns` fills from it."""
        c = cols.shape[1] // self.kernel_volume
        padded = cols.new_zeros(self.n_in + 1, c)
        return padded.index_add_(0, self.gather_rows, cols.reshape(-1, c))[1:]


class GridNeighborTable(NeighborTable):
    """The :class:`NeighborTable` of a stride-1 kernel, kept as the z windows of a grid
    (:class:`~transloc3d.sparse.grid.Grid` set up for the kernel): (n_out, k^2) window starts
    instead of (n_out, k^3) rows. Same :attr:`table`, :meth:`columns` and :meth:`add_columns`;
    the columns are gathered as whole k-cell windows of a cell array filled with the features,
    k times fewer and longer gathers, with no row table built (docs/engine.md, "Design notes":
    windowed im2col)."""

    def __init__(self, grid: Grid):
        self.grid = grid
        self.n_in = len(grid.slots)
        self.n_out = grid.n_out
        self.kernel_volume = grid.k**3
        self.starts = grid.starts(list(range(grid.k**2)), out_major=True).view(-1).long()
        self._num_pairs = None

    @property
    def table(self) -> torch.Tensor:
        """(n_out, kernel_volume) input rows, -1 where absent (built on every call)."""
        return (
            self.grid.lookup(list(range(self.grid.k**2)))
            .permute(1, 0, 2)
            .reshape(self.n_out, self.kernel_volume)
        )

    @property
    def gather_rows(self) -> torch.Tensor:
        """``table + 1``, flat (built on every call)."""
        return (self.table + 1).view(-1)

    def _cells(self, x: torch.Tensor) -> torch.Tensor:
        cells = x.new_zeros(self.grid.n_cells, x.shape[1])
        return cells.index_copy_(0, self.grid.slots, x)

    def columns(self, x: torch.Tensor) -> torch.Tensor:
        """As :meth:`NeighborTable.columns`."""
        cols = self.grid.windows(self._cells(x)).index_select(0, self.starts)
        return cols.view(self.n_out, self.kernel_volume * x.shape[1])

    def add_columns(self, cols: torch.Tensor) -> torch.Tensor:
        """As :meth:`NeighborTable.add_columns`."""
        g = self.grid
        c = cols.shape[1] // self.kernel_volume
        cells = (self.starts[:, None] + torch.arange(g.k, device=cols.device) * g.dilation).view(-1)
        grad = cols.new_zeros(g.n_cells, c).index_add_(0, cells, cols.reshape(-1, c))
        return grad.index_select(0, g.slots)
