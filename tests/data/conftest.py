"""Writers of tiny benchmarks in the real on-disk layout, for the data tests."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from transloc3d.data.benchmark.files import write_bin, write_locations_csv
from transloc3d.data.benchmark.layout import BUILTIN_LAYOUTS


def _cloud(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, size=(4096, 3))


def write_run(root: Path, dataset: str, run: str, train_rows, test_rows, layout=None) -> None:
    """One run: rows are (northing, easting); timestamps are 1000, 1001, ... per folder."""
    layout = layout or BUILTIN_LAYOUTS[dataset]
    for spec, rows in ((layout.train, train_rows), (layout.test, test_rows)):
        run_dir = root / layout.name / run
        ts = [str(1000 + i) for i in range(len(rows))]
        for t in ts:
            seed = zlib.crc32(f"{run}/{spec.folder}/{t}".encode())
            write_bin(run_dir / spec.folder / f"{t}.bin", _cloud(seed))
        write_locations_csv(run_dir / spec.csv, ts, np.asarray(rows, dtype=float).reshape(-1, 2))


@pytest.fixture
def bench_writer(tmp_path):
    """A function writing a run under tmp_path/bench; returns the benchmark root."""
    root = tmp_path / "bench"

    def write(dataset, run, train_rows, test_rows, layout=None):
        write_run(root, dataset, run, train_rows, test_rows, layout)
        return root

    return write


@pytest.fixture
def cli_main(monkeypatch):
    """The real `transloc3d` entry point with only this stage's subcommands registered, so that
    these tests do not depend on the other stages' imports."""
    from transloc3d import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ("transloc3d.cli.data",))
    return cli.main
