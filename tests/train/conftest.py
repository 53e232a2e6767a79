"""A tiny self-described benchmark and tiny training configs for the training tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from transloc3d.data.benchmark.files import write_bin, write_locations_csv
from transloc3d.data.benchmark.layout import (
    ALL_BUT_LAST,
    DatasetLayout,
    FolderSpec,
    write_protocol_file,
)
from transloc3d.train.config import config_from_mapping

SPEC = FolderSpec("submaps", "locations.csv")
LAYOUT = DatasetLayout("tiny", SPEC, SPEC)
#: A small MinkLoc3D on coarse voxels (a few hundred per cloud): steps of milliseconds.
TINY_MODEL = {"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16, "voxel_size": 0.05}


def place_cloud(northing: float, rng) -> np.ndarray:
    """A cloud that depends on the place (boxes placed by a hash of the 10 m cell) plus noise."""
    cell = np.random.default_rng(int(northing // 10) + 1000)
    centres = cell.uniform(-0.7, 0.7, size=(6, 3))
    pts = centres[rng.integers(0, 6, 4096)] + rng.normal(0, 0.08, size=(4096, 3))
    return np.clip(pts, -1, 1)


def write_tiny_benchmark(root: Path, runs: int = 4, per_run: int = 16, spacing: float = 5.0):
    """``runs`` runs along one line, a submap every ``spacing`` m: positives < 10 m apart."""
    rng = np.random.default_rng(0)
    names = [f"run{r:02d}" for r in range(runs)]
    for name in names:
        rows, stamps = [], []
        for i in range(per_run):
            north = i * spacing + rng.normal(0, 0.5)
            ts = str(1_000_000 + i)
            write_bin(root / "tiny" / name / SPEC.folder / f"{ts}.bin", place_cloud(north, rng))
            rows.append((north, 0.0))
            stamps.append(ts)
        write_locations_csv(root / "tiny" / name / SPEC.csv, stamps, np.array(rows))
    write_protocol_file(
        root / "tiny" / "protocol.json",
        LAYOUT,
        (),
        [{"name": "tiny", "runs": ALL_BUT_LAST}],
        [{"name": "tiny", "runs": names, "whole_area": True}],
    )
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return write_tiny_benchmark(tmp_path_factory.mktemp("tiny_bench"))


def tiny_config(root: Path, **sections):
    """A TrainConfig on the tiny benchmark; ``sections`` update the mapping (e.g. sampler=...)."""
    data = {
        "model": dict(TINY_MODEL),
        "data": {"root": str(root), "setting": "tiny", "workers": 0, "val_runs": ["tiny/run01"]},
        "sampler": {"batch_size": 8, "batch_size_limit": 16},
        "schedule": {"epochs": 2, "milestones": [1], "gamma": 0.5},
        "validation": {"every_epochs": 1, "batch_size": 8},
        "optim": {"lr": 1e-3},
        "seed": 3,
        # One thread: with other processes on the 2 cores, OpenMP's spinning threads made these
        # tiny steps 10x slower.
        "threads": 1,
    }
    for key, value in sections.items():
        if key != "model" and isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return config_from_mapping(data, "test config")
