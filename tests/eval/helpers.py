"""Tiny checkpoints and benchmarks in the real on-disk layout, for the evaluation tests."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch

from tests.recordings import write_pcd  # noqa: F401 (the street tests write PCD through it)
from transloc3d.data.benchmark.files import write_bin, write_locations_csv
from transloc3d.data.benchmark.layout import DatasetLayout, FolderSpec, write_protocol_file
from transloc3d.models import build_model
from transloc3d.models.checkpoint import save_checkpoint

#: A MinkLoc3D small enough that embedding a submap takes a few milliseconds.
TINY = {"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16, "voxel_size": 0.05}
LAYOUT = DatasetLayout(
    "tiny",
    FolderSpec("pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv"),
    FolderSpec("pointcloud_20m", "pointcloud_locations_20m.csv"),
)
COMMANDS = ("transloc3d.cli.data", "transloc3d.cli.eval", "transloc3d.cli.index")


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


def street_world(rng) -> np.ndarray:
    """A street in metres along x (-20..160 m): ground at z = 0, walls at y = +-8 m whose
    height varies along the street, and poles every 9 m."""
    xs = rng.uniform(-20, 160, 30000)
    ground = np.stack([xs, rng.uniform(-12, 12, 30000), rng.normal(0, 0.02, 30000)], 1)
    walls = []
    for side in (-8.0, 8.0):
        x = rng.uniform(-20, 160, 15000)
        h = 4 + 3 * np.sin(x / 7.0) ** 2
        walls.append(np.stack([x, np.full_like(x, side), rng.uniform(0, 1, 15000) * h], 1))
    px = np.arange(-20, 160, 9.0)
    poles = np.concatenate(
        [np.stack([np.full(60, p), np.full(60, 5.0), np.linspace(0, 5, 60)], 1) for p in px]
    )
    return np.concatenate([ground, *walls, poles])


def street_scan(world: np.ndarray, x: float) -> np.ndarray:
    """What a sensor 1.8 m above the street at (x, 0) sees within 30 m, in its own frame."""
    return world[np.abs(world[:, 0] - x) < 30] - [x, 0.0, 1.8]


def prepare_street_sequence(
    tmp_path: Path, cli_main, back: bool = True
) -> tuple[Path, np.ndarray, np.ndarray]:
    """PCD scans driving out along the street and back (x = 0, 10, ..., 60, 50, ..., 0, a scan
    every 5 s from t = 100 s; ``back=False``: out only) with TUM poses, through `transloc3d
    prepare-sequence` (--single-scan): returns the prepared run folder, the scans' x and their
    times."""
    world = street_world(np.random.default_rng(0))
    xs = np.arange(0, 61, 10).astype(float)
    if back:
        xs = np.concatenate([xs, np.arange(50, -1, -10)])
    times = 100.0 + 5.0 * np.arange(len(xs))
    scans = tmp_path / "scans"
    scans.mkdir()
    lines = []
    for i, (x, t) in enumerate(zip(xs, times, strict=True)):
        write_pcd(scans / f"scan{i:03d}.pcd", street_scan(world, x))
        lines.append(f"{t:.3f} {x} 0 1.8 0 0 0 1")
    poses = tmp_path / "poses.txt"
    poses.write_text("\n".join(lines) + "\n")
    out = tmp_path / "prepared"
    args = ["prepare-sequence", "--format", "pcd", "--scans", str(scans), "--poses", str(poses)]
    args += ["--out", str(out), "--dataset", "street", "--run", "r0", "--single-scan"]
    assert cli_main([*args, "--spacing", "10"]) == 0
    return out / "street" / "r0", xs, times
