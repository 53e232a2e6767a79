"""Stable sorts of small non-negative integers: the row orders of segment-sum plans and of block
maps."""

from __future__ import annotations

import numpy as np
import torch

#: Below this many keys a CPU sort goes through numpy, whose stable int16 sort is a radix sort
#: at every size (docs/engine.md, "Design notes": sort keys).
NUMPY_SORT_BELOW = 1 << 16


def stable_argsort(rows: torch.Tensor, n_rows: int) -> torch.Tensor:
    """The permutation that sorts the int64 ``rows`` (values in [0, ``n_rows``)) stably: equal
    values keep their order. Returns an int64 tensor on ``rows``' device, equal to
    ``torch.argsort(rows, stable=True)``.

    The keys sorted are the narrowest integers that hold ``n_rows`` values (int16, int32 or
    int64), since PyTorch's radix sort costs grow with the key width; fewer than
    :data:`NUMPY_SORT_BELOW` int16 keys on CPU are sorted by numpy."""
    if n_rows <= 1 << 16:
        keys = (rows - (1 << 15)).to(torch.int16)
        if keys.device.type == "cpu" and keys.numel() < NUMPY_SORT_BELOW:
            return torch.from_numpy(np.argsort(keys.numpy(), kind="stable"))
    else:
        keys = rows.to(torch.int32) if n_rows <= 1 << 31 else rows
    return torch.argsort(keys, stable=True)
