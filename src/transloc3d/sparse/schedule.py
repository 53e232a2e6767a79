"""GEMM scheduling: the steps in which a convolution multiplies the groups of a kernel map.

A step gathers the rows of one group (or of both groups of a couple, or of a few small couples)
and multiplies them by their weights in one GEMM, into consecutive rows of a product buffer.
Steps come in runs that share one buffer; each run carries the plan of the segment sum that
adds its products into the output (or input) rows. :meth:`KernelMap.schedule
<transloc3d.sparse.kernel_map.KernelMap.schedule>` caches the runs of every map.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch

from transloc3d.sparse.sorting import stable_argsort

if TYPE_CHECKING:
    from transloc3d.sparse.kernel_map import KernelMap

#: Small couples multiplied per batched GEMM step (``batch`` of :meth:`KernelMap.schedule`);
#: docs/engine.md, "Design notes": batched small couples.
COUPLES_PER_STEP = 4


class Step(NamedTuple):
    """One GEMM of a run: ``matrices`` matrices of ``rows`` rows each, whose products fill the
    run's buffer rows [start, start + matrices * rows), matrix by matrix.

    ``key`` indexes the weights: a weight row (maps without couples), a couple's index (maps
    with couples), or, for a step of several small couples, the int64 tensor of their indices;
    such a step pads each matrix to ``rows`` rows, and padding rows gather input row 0 and have
    output row ``n_out`` (outside every plan). ``first``: whether the step holds the first rows
    of its key's groups (the weight gradient is assigned there, accumulated in later pieces).
    ``rows_in`` / ``rows_out``: the input and output row of each of the step's buffer rows
    (views of the run's rows)."""

    key: int | torch.Tensor
    matrices: int
    start: int
    rows: int
    first: bool
    rows_in: torch.Tensor
    rows_out: torch.Tensor


@dataclass(frozen=True)
class Run:
    """Steps of a convolution whose products share one buffer and one segment sum.

    ``rows_in`` / ``rows_out``: the input and output row of every buffer row, in buffer order
    (padding rows included). ``order`` / ``offsets``: the segment-sum plan over the rows of the
    schedule's side, as ``embedding_bag`` takes it: the buffer rows sorted by that side's row
    (stable, padding rows left out) and the first position of every row in that order (``None``
    for side 0)."""

    steps: list[Step]
    rows_in: torch.Tensor
    rows_out: torch.Tensor
    order: torch.Tensor | None
    offsets: torch.Tensor | None

    @property
    def size(self) -> int:
        """Number of buffer rows the run's products fill."""
        return self.rows_in.numel()


class Piece(NamedTuple):
    """A step before it has a place in a buffer: ``matrices`` matrices of ``rows`` rows, under
    weight ``key`` (as :attr:`Step.key`).

    A plain piece takes rows [group_row, group_row + rows) of groups ``group`` .. ``group +
    matrices - 1``. A padded piece (``padded`` not empty) takes the whole of both groups of each
    couple whose first group ``padded`` lists, each padded to ``rows`` rows; its ``group`` and
    ``group_row`` are 0."""

    key: int | torch.Tensor
    matrices: int
    rows: int
    group: int = 0
    group_row: int = 0
    padded: tuple[int, ...] = ()


def schedule_runs(kmap: KernelMap, side: int, limit: int, piece: int, batch: int) -> list[Run]:
    """The runs of :meth:`KernelMap.schedule` (see there), uncached; ``piece`` >= 1."""
    runs = _fill_buffers(_pieces(kmap, side, piece, batch), limit)
    n_rows = kmap.n_in if side == 1 else kmap.n_out
    out = []
    for run in runs:
        rows_in, rows_out = _run_rows(kmap, run)
        order = offsets = None
        if side:
            rows = rows_in if side == 1 else rows_out
            # Padding rows (output n_rows) sort last and are left out of the plan.
            padded = any(p.padded for p in run)
            order = stable_argsort(rows, n_rows + padded)
            counts = torch.bincount(rows, minlength=n_rows + padded)[:n_rows]
            offsets = torch.cumsum(counts, 0) - counts
            if padded:
                order = order[: int(counts.sum())]
        starts = itertools.accumulate((p.matrices * p.rows for p in run), initial=0)
        # Each step's rows as views made once, not sliced on every call.
        steps = []
        for p, a in zip(run, starts):
            n = p.matrices * p.rows
            views = rows_in[a : a + n], rows_out[a : a + n]
            steps.append(Step(p.key, p.matrices, a, p.rows, p.group_row == 0, *views))
        out.append(Run(steps, rows_in, rows_out, order, offsets))
    return out


def _pieces(kmap: KernelMap, side: int, piece: int, batch: int) -> list[Piece]:
    """Every group (or couple) as equal pieces of ``piece`` to 2 * ``piece`` rows, in group order,
    then the couples of at most ``batch`` rows, :data:`COUPLES_PER_STEP` at a time by size."""
    unit = 2 if kmap.couples else 1
    if not kmap.couples or side != 2:
        batch = 0  # padded rows: harmless only where nothing but the output plan reads them
    pieces, small = [], []
    for u, g in enumerate(range(0, len(kmap.pairs), unit)):
        size = kmap.pairs[g][1].numel()
        if size <= batch:
            small.append((size, u, g))
            continue
        key = u if kmap.couples else kmap.pairs[g][0]
        # Equal pieces of piece..2 * piece rows: no group is split below twice the size,
        # and no piece is a small remainder.
        step = -(-size // max(1, size // piece))
        pieces += [Piece(key, unit, min(step, size - p0), g, p0) for p0 in range(0, size, step)]
    small.sort()
    for c0 in range(0, len(small), COUPLES_PER_STEP):
        chunk = small[c0 : c0 + COUPLES_PER_STEP]
        ids = torch.tensor([u for _, u, _ in chunk], device=kmap.pairs[0][1].device)
        pieces.append(Piece(ids, 2 * len(chunk), chunk[-1][0], padded=tuple(g for *_, g in chunk)))
    return pieces


def _fill_buffers(pieces: list[Piece], limit: int) -> list[list[Piece]]:
    """``pieces`` in order, cut into runs of at most ``limit`` buffer rows (or one piece)."""
    runs, current, n = [], [], 0
    for p in pieces:
        if current and n + p.matrices * p.rows > limit:
            runs.append(current)
            current, n = [], 0
        current.append(p)
        n += p.matrices * p.rows
    if current:
        runs.append(current)
    return runs


def _run_rows(kmap: KernelMap, run: list[Piece]) -> tuple[torch.Tensor, torch.Tensor]:
    """Input and output rows of a run's products, in buffer order: views of the flat rows
    when the run's pieces are whole groups one after the other, else a copy."""
    first, last = run[0], run[-1]
    whole = all(
        not p.padded and p.group_row == 0 and p.rows == kmap.pairs[p.group][1].numel() for p in run
    )
    # Batched small couples leave gaps between the other pieces' groups.
    whole = whole and all(b.group == a.group + a.matrices for a, b in zip(run, run[1:]))
    if whole:
        end = last.group + last.matrices
        return kmap.group_rows(1, first.group, end), kmap.group_rows(2, first.group, end)
    parts = []
    for p in run:
        if not p.padded:
            r0, r1 = p.group_row, p.group_row + p.rows
            parts += [
                (kmap.pairs[g][1][r0:r1], kmap.pairs[g][2][r0:r1])
                for g in range(p.group, p.group + p.matrices)
            ]
            continue
        for c in p.padded:  # each group padded to p.rows rows
            for g in (c, c + 1):
                rows_in, rows_out = kmap.pairs[g][1:]
                pad = p.rows - rows_in.numel()
                parts.append((rows_in, rows_out))
                if pad:
                    parts.append((rows_in.new_zeros(pad), rows_out.new_full((pad,), kmap.n_out)))
    return torch.cat([a for a, _ in parts]), torch.cat([b for _, b in parts])
