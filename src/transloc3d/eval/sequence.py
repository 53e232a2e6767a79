"""A sequence prepared by `transloc3d prepare-sequence`, read back for loop closure and indexes.

``load_prepared_sequence(path)`` takes the run folder (``OUT/<dataset>/<run>``) or a dataset
folder holding exactly one run, and returns the submap files in time order with their
timestamps (microseconds), positions (northing, easting in metres) and, when the sequence
recorded them in the dataset folder's ``sequence.json`` (as `prepare-sequence` writes it), the
preprocessing parameters of its submaps.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transloc3d.data.benchmark import PROTOCOL_FILE, load_benchmark, read_json
from transloc3d.data.preprocess import SubmapPreprocess

SEQUENCE_FILE = "sequence.json"


@dataclass
class PreparedSequence:
    """The submaps of one prepared run, sorted by timestamp."""

    root: Path  # benchmark root: files are relative to it
    dataset: str
    run: str
    files: list[str]
    timestamps_us: np.ndarray  # (n,) int64
    positions: np.ndarray  # (n, 2) northing, easting
    preprocess: SubmapPreprocess | None

    def __len__(self) -> int:
        return len(self.files)

    @property
    def path(self) -> Path:
        return self.root / self.dataset / self.run


def _preprocess_from(path: Path) -> SubmapPreprocess | None:
    if not path.is_file():
        return None
    doc = read_json(path)
    # prepare-sequence records {"config": {..., "preprocess": {...}}, "runs": {...}}.
    config = doc.get("config")
    block = config.get("preprocess") if isinstance(config, Mapping) else doc.get("preprocess")
    if not isinstance(block, Mapping):
        raise ValueError(f"{path}: no 'preprocess' object with the submap parameters")
    try:
        return SubmapPreprocess.from_dict(block)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_prepared_sequence(path: str | os.PathLike) -> PreparedSequence:
    """Read a prepared run (see the module docstring); bad layouts raise naming the folder."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: sequence folder not found")
    if (path / PROTOCOL_FILE).is_file():
        runs = sorted(p.name for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
        if len(runs) != 1:
            raise ValueError(
                f"{path}: a dataset folder with {len(runs)} runs ({', '.join(runs) or 'none'}); "
                "name one run folder"
            )
        path = path / runs[0]
    dataset_dir = path.parent
    if not (dataset_dir / PROTOCOL_FILE).is_file():
        raise FileNotFoundError(
            f"{path}: not a prepared sequence (no {dataset_dir / PROTOCOL_FILE}; "
            "make one with `transloc3d prepare-sequence`)"
        )
    bench = load_benchmark(dataset_dir.parent, dataset_dir.name)
    sub = bench.run(path.name).test
    if len(sub) == 0:
        raise ValueError(f"{path}: the sequence has no submaps")
    stamps = np.array([int(t) for t in sub.timestamps], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    files = sub.files()
    pre = _preprocess_from(dataset_dir / SEQUENCE_FILE)
    return PreparedSequence(
        bench.root,
        bench.dataset,
        path.name,
        [files[i] for i in order],
        stamps[order],
        sub.positions[order],
        pre,
    )
