"""A dataset prepared by `transloc3d prepare-sequence`: its ``sequence.json`` (how its runs were
cut and preprocessed, and where each came from), written and read here only, and its runs read
back for loop closure and indexes.

``read_sequence_info(dataset_dir)`` / ``write_sequence_info`` read and write the file as a
``SequenceInfo``. ``load_prepared_sequence(path)`` takes the run folder (``OUT/<dataset>/<run>``)
or a dataset folder holding exactly one run, and returns the submap files in time order with
their timestamps (microseconds), positions (northing, easting in metres) and, when the sequence
recorded them in the dataset folder's ``sequence.json`` (as `prepare-sequence` writes it), the
preprocessing parameters of its submaps.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transloc3d.data.benchmark.files import load_benchmark
from transloc3d.data.benchmark.layout import PROTOCOL_FILE, read_json
from transloc3d.data.lidar.frames import SENSOR, check_frame
from transloc3d.data.lidar.preprocess import SubmapPreprocess
from transloc3d.errors import InputError, MissingFileError
from transloc3d.utils.io import atomic_write_text

SEQUENCE_FILE = "sequence.json"
FORMAT, VERSION = "transloc3d.sequence", 1
POINTS = 4096  # points per submap
WINDOW_SPACING = 10.0  # metres between window centres unless given


@dataclass(frozen=True)
class SequenceConfig:
    """How a sequence is cut into submaps (window, spacing), the frame of their points and how
    each is preprocessed. ``spacing`` defaults to 10 m between windows, and to 0 (every scan) for
    ``single_scan``."""

    window: float = 20.0  # metres of trajectory accumulated per submap
    spacing: float | None = None  # metres between submap centres (see the class docstring)
    single_scan: bool = False  # one scan per submap (every `spacing` metres) instead of windows
    crop: float = 25.0  # half-size of the horizontal box around the submap centre
    ground: float = 0.3  # metres above the local ground estimate that count as ground
    ground_cell: float = 2.0
    seed: int = 0
    frame: str = SENSOR  # the submaps' frame convention (transloc3d.data.lidar.frames)
    min_points: int | None = None  # fewer points left: skipped, not padded (default 512)

    def __post_init__(self) -> None:
        if self.spacing is None:
            object.__setattr__(self, "spacing", 0.0 if self.single_scan else WINDOW_SPACING)
        if not self.window > 0:
            raise InputError(f"window ({self.window}) must be a positive number of metres")
        if self.single_scan and not self.spacing >= 0:
            raise InputError(f"spacing ({self.spacing}) must be >= 0 metres (0: every scan)")
        if not self.single_scan and not self.spacing > 0:
            raise InputError(
                f"spacing ({self.spacing}) between windows must be positive metres (0, every "
                "scan, is for --single-scan)"
            )
        check_frame(self.frame, "frame")
        self.preprocess()  # validates crop, ground, ground_cell, seed and min_points

    def preprocess(self) -> SubmapPreprocess:
        """The per-submap parameters, as the recogniser applies them to a query."""
        return SubmapPreprocess(
            self.crop, self.ground, self.ground_cell, POINTS, self.seed, self.frame, self.min_points
        )

    def to_dict(self) -> dict:
        """What sequence.json records: the cutting and the preprocessing."""
        return {
            "window": self.window,
            "spacing": self.spacing,
            "single_scan": self.single_scan,
            "preprocess": self.preprocess().to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "sequence config") -> SequenceConfig:
        """The config ``to_dict`` wrote (a preprocessing without ``frame`` reads as
        ``LEGACY_FRAME``, see ``SubmapPreprocess.from_dict``); bad keys refused naming ``where``."""
        if not isinstance(d, Mapping) or not isinstance(d.get("preprocess"), Mapping):
            raise InputError(f"{where}: no 'preprocess' object with the submap parameters")
        unknown = sorted(set(d) - {"window", "spacing", "single_scan", "preprocess"})
        if unknown:
            raise InputError(f"{where}: unknown keys {', '.join(unknown)}")
        try:
            pre = SubmapPreprocess.from_dict(d["preprocess"])
            if pre.points != POINTS:
                raise InputError(f"points {pre.points}, prepare-sequence writes {POINTS}")
            return cls(
                window=d.get("window", 20.0),
                spacing=d.get("spacing"),
                single_scan=bool(d.get("single_scan", False)),
                crop=pre.crop,
                ground=pre.ground,
                ground_cell=pre.ground_cell,
                seed=pre.seed,
                frame=pre.frame,
                min_points=pre.min_points,
            )
        except ValueError as exc:
            raise InputError(f"{where}: {exc}") from None


@dataclass
class SequenceInfo:
    """A prepared dataset's sequence.json: the config every run of it was prepared with and,
    per run, its provenance (format, scans, poses, pairing, scans used, submaps)."""

    config: SequenceConfig
    runs: dict[str, dict] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "config": self.config.to_dict(),
            "runs": self.runs,
        }


def read_sequence_info(dataset_dir: str | os.PathLike) -> SequenceInfo:
    """A prepared dataset's sequence.json; a missing, foreign or malformed file raises naming
    it. ``info.config.preprocess()`` prepares queries the way its submaps were."""
    path = Path(dataset_dir) / SEQUENCE_FILE
    doc = read_json(path)
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise InputError(f"{path}: not a transloc3d sequence file (format/version)")
    if not isinstance(doc.get("runs"), dict):
        raise InputError(f"{path}: missing or malformed 'runs'")
    return SequenceInfo(SequenceConfig.from_dict(doc.get("config"), str(path)), doc["runs"])


def write_sequence_info(dataset_dir: str | os.PathLike, info: SequenceInfo) -> Path:
    """Write ``dataset_dir/sequence.json`` atomically."""
    path = Path(dataset_dir) / SEQUENCE_FILE
    atomic_write_text(path, json.dumps(info.to_dict(), indent=2) + "\n")
    return path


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


def load_prepared_sequence(path: str | os.PathLike) -> PreparedSequence:
    """Read a prepared run (see the module docstring); bad layouts raise naming the folder."""
    path = Path(path)
    if not path.is_dir():
        raise MissingFileError(f"{path}: sequence folder not found")
    if (path / PROTOCOL_FILE).is_file():
        runs = sorted(p.name for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
        if len(runs) != 1:
            raise InputError(
                f"{path}: a dataset folder with {len(runs)} runs ({', '.join(runs) or 'none'}); "
                "name one run folder"
            )
        path = path / runs[0]
    dataset_dir = path.parent
    if not (dataset_dir / PROTOCOL_FILE).is_file():
        raise MissingFileError(
            f"{path}: not a prepared sequence (no {dataset_dir / PROTOCOL_FILE}; "
            "make one with `transloc3d prepare-sequence`)"
        )
    bench = load_benchmark(dataset_dir.parent, dataset_dir.name)
    sub = bench.run(path.name).test
    if len(sub) == 0:
        raise InputError(f"{path}: the sequence has no submaps")
    stamps = np.array([int(t) for t in sub.timestamps], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    files = sub.files()
    info_file = dataset_dir / SEQUENCE_FILE
    pre = read_sequence_info(dataset_dir).config.preprocess() if info_file.is_file() else None
    return PreparedSequence(
        bench.root,
        bench.dataset,
        path.name,
        [files[i] for i in order],
        stamps[order],
        sub.positions[order],
        pre,
    )
