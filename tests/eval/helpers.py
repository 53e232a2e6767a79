"""Tiny checkpoints and benchmarks in the real on-disk layout, for the evaluation tests."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch

from transloc3d.data.benchmark import DatasetLayout, FolderSpec, write_bin, write_locations_csv
from transloc3d.data.protocol import write_protocol_file
from transloc3d.models import build_model
from transloc3d.models.checkpoint import save_checkpoint

#: A MinkLoc3D small enough that embedding a submap takes a few milliseconds.
TINY = {"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16, "voxel_size": 0.05}
LAYOUT = DatasetLayout(
    "tiny",
    FolderSpec("pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv"),
    FolderSpec("pointcloud_20m", "pointcloud_locations_20m.csv"),
)
COMMANDS = ("transloc3d.data.commands", "transloc3d.eval.commands", "transloc3d.retrieval.commands")


def make_checkpoint(path: Path, seed: int = 0, config: dict | None = None) -> Path:
    """A checkpoint of a randomly initialised tiny model (``seed`` picks the weights)."""
    torch.manual_seed(seed)
    save_checkpoint(path, build_model(dict(config or TINY)))
    return path


def place_cloud(place: int, run: str, noise: float = 0.02) -> np.ndarray:
    """A 4096-point submap in [-1, 1]: a per-place layout of blobs, jittered per run, so that
    submaps of one place look alike and different places do not."""
    rng = np.random.default_rng(place)
    centres = rng.uniform(-0.8, 0.8, size=(12, 3))
    run_rng = np.random.default_rng(zlib.crc32(f"{run}/{place}".encode()))
    pts = centres[run_rng.integers(0, 12, 4096)] + run_rng.normal(0, 0.08, (4096, 3))
    pts += run_rng.normal(0, noise, (1, 3))
    return np.clip(pts, -1, 1)


def write_dataset(root: Path, runs: dict[str, list[tuple[float, float, int]]]) -> Path:
    """``root/tiny``: runs of (northing, easting, place) test submaps (the training folder holds
    the same), every run a test run over the whole area; returns the benchmark root."""
    for run, rows in runs.items():
        run_dir = root / LAYOUT.name / run
        ts = [str(1_000_000 * (i + 1)) for i in range(len(rows))]
        pos = np.array([(n, e) for n, e, _ in rows], dtype=float).reshape(-1, 2)
        for spec in (LAYOUT.train, LAYOUT.test):
            for t, (_, _, place) in zip(ts, rows, strict=True):
                write_bin(run_dir / spec.folder / f"{t}.bin", place_cloud(place, run))
            write_locations_csv(run_dir / spec.csv, ts, pos)
    write_protocol_file(
        root / LAYOUT.name / "protocol.json",
        LAYOUT,
        (),
        [],
        [{"name": "tiny", "runs": sorted(runs), "whole_area": True, "neighbour_radius": 25.0}],
    )
    return root
