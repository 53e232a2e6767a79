"""The search builder of kernel maps: binary search of the packed keys, for any coordinate range.

Slower than the grid builder (:mod:`~transloc3d.sparse.grid`), with the same maps; used where
the grid's tables would not fit, and for transposed maps.
"""

from __future__ import annotations

import torch

from transloc3d.sparse.coords import CoordinateSet, offset_key, pack_keys
from transloc3d.sparse.kernel_map import KernelMap, kernel_offsets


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
    transposed). ``step`` is the input stride times the dilation, in finest units.
    ``weight_rows`` restricts the offsets looked up (default: all), in the order given; every
    group's outputs ascend."""
    offs = kernel_offsets(kernel_size) * step
    if transposed:
        offs = -offs
    rows = range(offs.shape[0]) if weight_rows is None else weight_rows
    dkeys = pack_keys(dst.coords)
    steps = offset_key(offs).tolist()
    pairs = [(w, *_pairs_of_row(src.lookup(dkeys + steps[w]))) for w in rows]
    return KernelMap(pairs, len(src), len(dst))
