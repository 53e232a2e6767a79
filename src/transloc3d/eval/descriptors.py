"""Descriptors of benchmark submaps, computed in batches (with a progress bar if asked)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from transloc3d.data.benchmark.files import read_bin


def embed_files(
    model,
    root: str | os.PathLike,
    files: Sequence[str],
    batch_size: int = 16,
    progress: bool = False,
    desc: str = "descriptors",
) -> np.ndarray:
    """(len(files), D) float32 descriptors of benchmark submaps (paths relative to ``root``),
    in eval mode; each file is validated as it is read (see ``read_bin``)."""
    root = Path(root)
    out = np.zeros((len(files), model.descriptor_size), dtype=np.float32)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), desc=desc, unit="cloud", leave=False)
    try:
        for i in range(0, len(files), batch_size):
            chunk = files[i : i + batch_size]
            clouds = [torch.from_numpy(read_bin(root / f)).float() for f in chunk]
            out[i : i + len(chunk)] = model.embed(clouds, batch_size=batch_size).cpu().numpy()
            if bar is not None:
                bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return out
