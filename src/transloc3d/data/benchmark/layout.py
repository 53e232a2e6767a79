"""How a dataset lays out its runs and describes itself: the built-in layouts and protocol.json.

The Oxford and in-house layouts are built in; any other dataset folder (the synthetic city, a
user's own sequences) describes itself in ``<root>/<dataset>/protocol.json``: its layout, its
test regions, training settings and test sets. ``benchmark`` (reading runs) and ``protocol``
(tuples and test sets) both build on this module and re-export its names, so neither has to
import the other to find a dataset's layout.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError, MissingFileError
from transloc3d.utils.io import atomic_write_text
from transloc3d.utils.paths import path_component

PROTOCOL_FILE = "protocol.json"
ALL_BUT_LAST = "all_but_last"


@dataclass(frozen=True)
class FolderSpec:
    """One submap folder of a run and the CSV that lists it."""

    folder: str
    csv: str


@dataclass(frozen=True)
class DatasetLayout:
    """Where a dataset's runs keep their training and test submaps."""

    name: str
    train: FolderSpec
    test: FolderSpec


OXFORD_LAYOUT = DatasetLayout(
    "oxford",
    FolderSpec("pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv"),
    FolderSpec("pointcloud_20m", "pointcloud_locations_20m.csv"),
)
INHOUSE_LAYOUT = DatasetLayout(
    "inhouse_datasets",
    FolderSpec("pointcloud_25m_10", "pointcloud_centroids_10.csv"),
    FolderSpec("pointcloud_25m_25", "pointcloud_centroids_25.csv"),
)
BUILTIN_LAYOUTS = {"oxford": OXFORD_LAYOUT, "inhouse_datasets": INHOUSE_LAYOUT}
DATASET_ALIASES = {"inhouse": "inhouse_datasets"}


def canonical_dataset(name: str) -> str:
    """The dataset's folder name (``inhouse`` is accepted for ``inhouse_datasets``); a name
    that is not a plain folder name (``../x``) is refused."""
    return path_component(DATASET_ALIASES.get(name, name), "dataset")


@dataclass(frozen=True)
class Region:
    """A square test region: strictly within half_width of the centre on both axes."""

    northing: float
    easting: float
    half_width: float = 150.0

    def contains(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        return (np.abs(p[:, 0] - self.northing) < self.half_width) & (
            np.abs(p[:, 1] - self.easting) < self.half_width
        )


def in_regions(positions: np.ndarray, regions: tuple[Region, ...]) -> np.ndarray:
    """Boolean mask: which positions lie inside any of the regions."""
    mask = np.zeros(len(positions), dtype=bool)
    for r in regions:
        mask |= r.contains(positions)
    return mask


# A run list: ALL_BUT_LAST, indices into the sorted runs, or run names.
RunSpec = str | tuple[int, ...] | tuple[str, ...]


@dataclass(frozen=True)
class TrainingSource:
    """One dataset's runs in a training setting, with the regions its submaps must lie outside."""

    dataset: str
    runs: RunSpec
    excluded_regions: tuple[Region, ...]


@dataclass(frozen=True)
class TrainingSetting:
    """How training tuples are generated; ``name`` names the classic pickle."""

    name: str
    sources: tuple[TrainingSource, ...]
    positive_radius: float = 10.0
    non_negative_radius: float = 50.0


@dataclass(frozen=True)
class TestSetting:
    """One evaluation set: each run is a database and a query set (its submaps in the regions)."""

    name: str
    dataset: str
    runs: RunSpec
    regions: tuple[Region, ...]
    whole_area: bool = False
    neighbour_radius: float = 25.0


@dataclass(frozen=True)
class DatasetProtocol:
    """A self-described dataset (protocol.json): its layout, training settings and test sets."""

    layout: DatasetLayout
    training: tuple[TrainingSetting, ...]
    tests: tuple[TestSetting, ...]


def _regions_from_json(items, where: str) -> tuple[Region, ...]:
    try:
        return tuple(
            Region(float(r["northing"]), float(r["easting"]), float(r.get("half_width", 150.0)))
            for r in items
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: bad region list ({exc})") from exc


def _runs_from_json(value, where: str) -> RunSpec:
    if value == ALL_BUT_LAST:
        return ALL_BUT_LAST
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple(value)
    if isinstance(value, list) and all(isinstance(v, int) for v in value):
        return tuple(value)
    raise InputError(f"{where}: runs must be {ALL_BUT_LAST!r}, a list of names or of indices")


def load_protocol_file(path: str | os.PathLike) -> DatasetProtocol:
    """Read a dataset's protocol.json (written by ``write_protocol_file``)."""
    path = Path(path)
    d = read_json(path)
    try:
        name = path_component(d["dataset"], "dataset", path)
        layout = DatasetLayout(
            name,
            *(
                FolderSpec(
                    path_component(d[part]["folder"], f"{part}.folder", path),
                    path_component(d[part]["csv"], f"{part}.csv", path),
                )
                for part in ("train", "test")
            ),
        )
        regions = _regions_from_json(d.get("regions", []), str(path))
        training = tuple(
            TrainingSetting(
                t["name"],
                (TrainingSource(name, _runs_from_json(t["runs"], str(path)), regions),),
                float(t.get("positive_radius", 10.0)),
                float(t.get("non_negative_radius", 50.0)),
            )
            for t in d.get("training", [])
        )
        tests = tuple(
            TestSetting(
                t["name"],
                name,
                _runs_from_json(t["runs"], str(path)),
                regions,
                bool(t.get("whole_area", False)),
                float(t.get("neighbour_radius", 25.0)),
            )
            for t in d.get("test_sets", [])
        )
    except (KeyError, TypeError) as exc:
        raise InputError(f"{path}: missing or malformed field {exc}") from exc
    if path.parent.name != name:
        raise InputError(f"{path}: dataset {name!r} does not match its folder {path.parent.name!r}")
    run_lists = [(t.name, t.sources[0].runs) for t in training] + [(t.name, t.runs) for t in tests]
    for what, runs in run_lists:
        for r in runs if runs != ALL_BUT_LAST else ():
            if isinstance(r, str):
                path_component(r, f"{what}: run", path)
            if isinstance(r, str) and not (path.parent / r).is_dir():
                raise InputError(f"{path}: {what!r} names unknown run {r!r} (no {path.parent / r})")
    return DatasetProtocol(layout, training, tests)


def write_protocol_file(
    path: str | os.PathLike,
    layout: DatasetLayout,
    regions: tuple[Region, ...],
    training: list[dict],
    tests: list[dict],
) -> None:
    """Write protocol.json; ``training`` and ``tests`` entries are dicts of the JSON fields."""
    doc = {
        "format": "transloc3d.protocol",
        "version": 1,
        "dataset": layout.name,
        "train": asdict(layout.train),
        "test": asdict(layout.test),
        "regions": [asdict(r) for r in regions],
        "training": training,
        "test_sets": tests,
    }
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")


def dataset_protocol(root: str | os.PathLike, dataset: str) -> DatasetProtocol | None:
    """The dataset's own protocol.json, or None for the built-in (Oxford, in-house) datasets."""
    path = Path(root) / canonical_dataset(dataset) / PROTOCOL_FILE
    return load_protocol_file(path) if path.is_file() else None


def dataset_layout(root: str | os.PathLike, dataset: str) -> DatasetLayout:
    """The layout of ``root/dataset``: from its protocol.json if present, else a built-in one."""
    dataset = canonical_dataset(dataset)
    proto = Path(root) / dataset / PROTOCOL_FILE
    if proto.is_file():
        return load_protocol_file(proto).layout
    if dataset in BUILTIN_LAYOUTS:
        return BUILTIN_LAYOUTS[dataset]
    raise MissingFileError(
        f"{proto}: no protocol file, and {dataset!r} is not a built-in dataset "
        f"({', '.join(BUILTIN_LAYOUTS)})"
    )


def read_json(path: Path) -> dict:
    """Read a JSON object; a malformed file raises ValueError naming it."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: invalid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data
