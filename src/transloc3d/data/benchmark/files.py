"""The PointNetVLAD benchmark layout on disk: reading and validating runs, CSVs and submaps.

Layout (as PointNetVLAD distributes the benchmark)::

    <root>/<dataset>/<run>/<folder>/<timestamp>.bin      4096 x 3 float64, finite, in [-1, 1]
    <root>/<dataset>/<run>/<csv>                          columns timestamp,northing,easting

The Oxford and in-house layouts are built in; any other dataset folder (the synthetic city, a
user's own sequences) describes itself in ``<root>/<dataset>/protocol.json`` (see ``layout``,
whose names this module re-exports). Every problem found is reported with the file it concerns.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Everything of the layout module that callers import from here, where it used to live.
from transloc3d.data.benchmark.layout import (  # noqa: F401
    BUILTIN_LAYOUTS,
    DATASET_ALIASES,
    INHOUSE_LAYOUT,
    OXFORD_LAYOUT,
    PROTOCOL_FILE,
    DatasetLayout,
    FolderSpec,
    canonical_dataset,
    dataset_layout,
    read_json,
)
from transloc3d.errors import InputError, MissingFileError
from transloc3d.utils.io import atomic_path
from transloc3d.utils.paths import inside

POINTS_PER_SUBMAP = 4096
BIN_BYTES = POINTS_PER_SUBMAP * 3 * 8
CSV_COLUMNS = ("timestamp", "northing", "easting")
# Problems listed in one error message; the count of the rest is given.
MAX_LISTED_PROBLEMS = 20


class BenchmarkError(InputError):
    """Invalid benchmark data; ``problems`` holds one line per problem, each naming its file."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        shown = self.problems[:MAX_LISTED_PROBLEMS]
        more = len(self.problems) - len(shown)
        text = f"{len(self.problems)} problem(s) in the benchmark data:\n  " + "\n  ".join(shown)
        if more:
            text += f"\n  ... and {more} more"
        super().__init__(text)


@dataclass(frozen=True)
class SubmapList:
    """The submaps of one folder of one run, in CSV order."""

    dataset: str
    run: str
    folder: str  # relative to the benchmark root, e.g. "oxford/<run>/pointcloud_20m"
    timestamps: tuple[str, ...]
    positions: np.ndarray  # (n, 2) float64: northing, easting

    def __len__(self) -> int:
        return len(self.timestamps)

    def files(self) -> list[str]:
        """Paths of the submaps relative to the benchmark root."""
        return [f"{self.folder}/{ts}.bin" for ts in self.timestamps]


@dataclass(frozen=True)
class Run:
    """One run of a dataset: its training and its test submaps."""

    name: str
    train: SubmapList
    test: SubmapList


@dataclass
class Benchmark:
    """One dataset of a benchmark root: its runs, sorted by name as the protocol indexes them."""

    root: Path
    layout: DatasetLayout
    runs: list[Run]

    @property
    def dataset(self) -> str:
        return self.layout.name

    def run_names(self) -> list[str]:
        return [r.name for r in self.runs]

    def run(self, name: str) -> Run:
        for r in self.runs:
            if r.name == name:
                return r
        raise InputError(f"{self.root / self.dataset}: unknown run {name!r}")

    def path(self, rel: str) -> Path:
        return self.root / rel

    def csv_paths(self) -> list[Path]:
        out = []
        for r in self.runs:
            for spec in (self.layout.train, self.layout.test):
                out.append(self.root / self.dataset / r.name / spec.csv)
        return out


def check_bin_bytes(data: bytes) -> str | None:
    """What is wrong with the bytes of a submap .bin, or None if it is valid."""
    if len(data) != BIN_BYTES:
        hint = ""
        if len(data) == BIN_BYTES // 2:
            hint = " (this is 4096 x 3 float32: the benchmark stores float64)"
        elif len(data) % 24 == 0 and len(data):
            hint = f" ({len(data) // 24} points of float64 instead of {POINTS_PER_SUBMAP})"
        elif len(data) % 8:
            hint = " (not a whole number of float64 values: truncated?)"
        return f"{len(data)} bytes, expected {BIN_BYTES} (4096 x 3 float64){hint}"
    pts = np.frombuffer(data, dtype="<f8")
    bad = ~np.isfinite(pts)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"{int(bad.sum())} non-finite value(s), first at point {i // 3} axis {i % 3}"
    out = np.abs(pts) > 1.0
    if out.any():
        i = int(np.flatnonzero(out)[0])
        return (
            f"{int(out.sum())} value(s) outside [-1, 1], first {float(pts[i])!r} at point {i // 3} "
            f"axis {i % 3}"
        )
    return None


def read_bin(path: str | os.PathLike, validate: bool = True) -> np.ndarray:
    """Read one benchmark submap as a (4096, 3) float64 array; a bad file raises ValueError."""
    path = Path(path)
    data = path.read_bytes()
    if validate:
        problem = check_bin_bytes(data)
        if problem:
            raise InputError(f"{path}: {problem}")
    return np.frombuffer(data, dtype="<f8").reshape(-1, 3).copy()


def write_bin(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write a submap atomically after checking it meets the benchmark's format."""
    pts = np.ascontiguousarray(points, dtype="<f8")
    data = pts.tobytes()
    if pts.shape != (POINTS_PER_SUBMAP, 3) or check_bin_bytes(data):
        raise InputError(f"{path}: refusing to write {pts.shape}: {check_bin_bytes(data)}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def read_locations_csv(path: Path, problems: list[str]) -> tuple[list[str], np.ndarray] | None:
    """Parse a timestamp,northing,easting CSV; problems are appended, None if unreadable."""
    if not path.is_file():
        problems.append(f"{path}: missing CSV")
        return None
    timestamps: list[str] = []
    coords: list[tuple[float, float]] = []
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            problems.append(f"{path}: empty CSV (expected header {','.join(CSV_COLUMNS)})")
            return None
        header = [h.strip() for h in header]
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            problems.append(
                f"{path}: header {','.join(header)} lacks column(s) {', '.join(missing)}"
            )
            return None
        cols = [header.index(c) for c in CSV_COLUMNS]
        seen: set[str] = set()
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                problems.append(f"{path}: line {lineno}: {len(row)} fields, expected {len(header)}")
                continue
            ts, north, east = (row[c].strip() for c in cols)
            if not ts.isdigit():
                problems.append(f"{path}: line {lineno}: timestamp {ts!r} is not an integer")
                continue
            try:
                n, e = float(north), float(east)
            except ValueError:
                problems.append(f"{path}: line {lineno}: northing/easting {north!r},{east!r}")
                continue
            if not (math.isfinite(n) and math.isfinite(e)):
                problems.append(f"{path}: line {lineno}: non-finite position {north},{east}")
                continue
            if ts in seen:
                problems.append(f"{path}: line {lineno}: duplicate timestamp {ts}")
                continue
            seen.add(ts)
            timestamps.append(ts)
            coords.append((n, e))
    return timestamps, np.asarray(coords, dtype=np.float64).reshape(-1, 2)


def _read_folder(
    root: Path, layout: DatasetLayout, run: str, spec: FolderSpec, problems: list[str]
) -> SubmapList:
    # The dataset folder may be a link (a large dataset kept elsewhere); what its files name
    # must stay inside it.
    ds_dir = root / layout.name
    run_dir = inside(ds_dir, ds_dir / run, "run folder")
    parsed = read_locations_csv(inside(ds_dir, run_dir / spec.csv, "CSV"), problems)
    timestamps, positions = parsed if parsed else ([], np.zeros((0, 2)))
    folder = inside(ds_dir, run_dir / spec.folder, "submap folder")
    if not folder.is_dir():
        problems.append(f"{folder}: missing submap folder")
        present: set[str] = set()
    else:
        present = set()
        with os.scandir(folder) as entries:
            for e in entries:
                if e.name.endswith(".bin"):
                    if e.is_symlink():  # a link may lead anywhere: it must stay inside
                        inside(ds_dir, e.path, "submap")
                    present.add(e.name[:-4])
    if parsed and folder.is_dir():
        for ts in timestamps:
            if ts not in present:
                problems.append(f"{folder / (ts + '.bin')}: listed in {spec.csv} but missing")
        for ts in sorted(present - set(timestamps)):
            problems.append(f"{folder / (ts + '.bin')}: has no row in {run_dir / spec.csv}")
    return SubmapList(
        layout.name, run, f"{layout.name}/{run}/{spec.folder}", tuple(timestamps), positions
    )


def load_benchmark(root: str | os.PathLike, dataset: str) -> Benchmark:
    """Read a dataset's runs and CSVs and check every CSV row against the files on disk.

    Raises FileNotFoundError if the dataset folder is missing and BenchmarkError (a ValueError)
    listing every malformed CSV, missing file and unlisted .bin. The .bin contents are checked by
    ``validate_bins``.
    """
    root = Path(root)
    layout = dataset_layout(root, dataset)
    ds_dir = root / layout.name
    if not ds_dir.is_dir():
        raise MissingFileError(f"{ds_dir}: dataset folder not found")
    names = sorted(p.name for p in ds_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not names:
        raise BenchmarkError([f"{ds_dir}: no runs"])
    problems: list[str] = []
    runs = [
        Run(
            name,
            _read_folder(root, layout, name, layout.train, problems),
            _read_folder(root, layout, name, layout.test, problems),
        )
        for name in names
    ]
    if problems:
        raise BenchmarkError(problems)
    return Benchmark(root, layout, runs)


def validate_bins(bench: Benchmark, progress: bool = False) -> int:
    """Read every submap of ``bench`` and check its format; returns the number checked."""
    files = [f for r in bench.runs for s in (r.train, r.test) for f in s.files()]
    problems = []
    it = files
    if progress:
        from tqdm import tqdm

        it = tqdm(files, desc=f"checking {bench.dataset}", unit="bin", leave=False)
    for rel in it:
        path = bench.path(rel)
        problem = check_bin_bytes(path.read_bytes())
        if problem:
            problems.append(f"{path}: {problem}")
    if problems:
        raise BenchmarkError(problems)
    return len(files)


def write_locations_csv(path: str | os.PathLike, timestamps, positions: np.ndarray) -> None:
    """Write a timestamp,northing,easting CSV atomically, positions at full precision."""
    lines = [",".join(CSV_COLUMNS)]
    for ts, (n, e) in zip(timestamps, np.asarray(positions, dtype=np.float64), strict=True):
        lines.append(f"{ts},{float(n)!r},{float(e)!r}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
