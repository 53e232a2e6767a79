"""The user's own LiDAR: KITTI odometry and PCD/PLY scans with a poses file, cut into submaps in
the benchmark format so that databases can be built and evaluated on them.

Frames: scans are moved into the frame of the first scan's sensor (z up for a level-mounted
LiDAR), and submap positions are that frame's (y, x) as (northing, easting), in metres.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transloc3d.data.benchmark import (
    PROTOCOL_FILE,
    DatasetLayout,
    FolderSpec,
    write_bin,
    write_locations_csv,
)
from transloc3d.data.preprocess import (
    EmptySubmapError,
    SubmapPreprocess,
    preprocess_with_count,
)
from transloc3d.utils.io import atomic_dir

POINTS = 4096


# --- scan readers ------------------------------------------------------------------------------


def read_kitti_scan(path: str | os.PathLike) -> np.ndarray:
    """A KITTI velodyne scan (float32 x, y, z, reflectance) as (n, 3) float64."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        raise ValueError(f"{path}: {len(data)} bytes is not a whole number of float32 x4 points")
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)


_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("I", 8): "i8",
    ("U", 8): "u8",
}


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """x, y, z of a PCD file (DATA ascii or binary) as (n, 3) float64."""
    path = Path(path)
    raw = path.read_bytes()
    header, pos = {}, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = (
            int(header["POINTS"][0])
            if "POINTS" in header
            else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        )
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{path}: malformed PCD header ({exc})") from exc
    if not {"x", "y", "z"} <= set(fields):
        raise ValueError(f"{path}: PCD fields {fields} lack x, y, z")
    if kind == "ascii":
        rows = np.loadtxt(raw[pos:].decode().splitlines(), ndmin=2)
        offsets = np.cumsum([0] + counts)
        cols = [offsets[fields.index(a)] for a in "xyz"]
        return rows[:n, cols].astype(np.float64)
    if kind != "binary":
        raise ValueError(f"{path}: PCD DATA {kind} is not supported (use ascii or binary)")
    dtype = np.dtype(
        [
            (f, "<" + _PCD_TYPES[(t, s)], (c,))
            for f, s, t, c in zip(fields, sizes, types, counts, strict=True)
        ]
    )
    if len(raw) - pos < n * dtype.itemsize:
        raise ValueError(f"{path}: truncated PCD: {n} points need {n * dtype.itemsize} bytes")
    rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
    return np.stack([rec[a][:, 0] for a in "xyz"], 1).astype(np.float64)


_PLY_TYPES = {
    "char": "i1",
    "uchar": "u1",
    "short": "i2",
    "ushort": "u2",
    "int": "i4",
    "uint": "u4",
    "float": "f4",
    "double": "f8",
    "int8": "i1",
    "uint8": "u1",
    "int16": "i2",
    "uint16": "u2",
    "int32": "i4",
    "uint32": "u4",
    "float32": "f4",
    "float64": "f8",
}


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """x, y, z of a PLY file's vertices (ascii or binary, vertex element first) as (n, 3)."""
    path = Path(path)
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    body = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", "replace").splitlines()
    fmt, n, props, in_vertex, first = None, 0, [], False, None
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            first = first or parts[1]
            if in_vertex:
                n = int(parts[2])
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise ValueError(f"{path}: list properties on vertices are not supported")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if first != "vertex" or not {"x", "y", "z"} <= {p for p, _ in props}:
        raise ValueError(f"{path}: PLY needs a first element 'vertex' with x, y, z")
    names = [p for p, _ in props]
    if fmt == "ascii":
        rows = np.loadtxt(raw[body:].decode().splitlines()[:n], ndmin=2)
        return rows[:, [names.index(a) for a in "xyz"]].astype(np.float64)
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if order is None:
        raise ValueError(f"{path}: unknown PLY format {fmt!r}")
    dtype = np.dtype([(p, order + t) for p, t in props])
    if len(raw) - body < n * dtype.itemsize:
        raise ValueError(f"{path}: truncated PLY: {n} vertices need {n * dtype.itemsize} bytes")
    rec = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
    return np.stack([rec[a] for a in "xyz"], 1).astype(np.float64)


# --- poses -------------------------------------------------------------------------------------


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 4, 4) poses and timestamps (seconds, or None): 12 values per line (KITTI 3 x 4),
    16 (4 x 4) or 8 (TUM: time x y z qx qy qz qw)."""
    path = Path(path)
    poses, times = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            v = np.array([float(x) for x in line.replace(",", " ").split()])
        except ValueError as exc:
            raise ValueError(f"{path}: line {lineno}: {exc}") from exc
        m = np.eye(4)
        if len(v) == 12:
            m[:3] = v.reshape(3, 4)
        elif len(v) == 16:
            m = v.reshape(4, 4)
        elif len(v) == 8:
            m[:3, :3], m[:3, 3] = _quat_to_matrix(v[4:]), v[1:4]
            times.append(v[0])
        else:
            raise ValueError(f"{path}: line {lineno}: {len(v)} values (expected 12, 16 or 8)")
        if not np.isfinite(m).all():
            raise ValueError(f"{path}: line {lineno}: non-finite pose")
        poses.append(m)
    if not poses:
        raise ValueError(f"{path}: no poses")
    return np.stack(poses), (np.array(times) if times else None)


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """The 4 x 4 velodyne-to-camera transform ``Tr`` of a KITTI calib.txt."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Tr:"):
            m = np.eye(4)
            m[:3] = np.array([float(x) for x in line.split()[1:13]]).reshape(3, 4)
            return m
    raise ValueError(f"{path}: no 'Tr:' line (velodyne to camera)")


# --- submaps -----------------------------------------------------------------------------------


@dataclass
class SequenceConfig:
    window: float = 20.0  # metres of trajectory accumulated per submap
    spacing: float = 10.0  # metres between submap centres
    single_scan: bool = False  # one scan per submap (every `spacing` metres) instead of windows
    crop: float = 25.0  # half-size of the horizontal box around the submap centre
    ground: float = 0.3  # metres above the local ground estimate that count as ground
    ground_cell: float = 2.0
    seed: int = 0

    def preprocess(self) -> SubmapPreprocess:
        """The per-submap parameters, as the recogniser applies them to a query."""
        return SubmapPreprocess(self.crop, self.ground, self.ground_cell, POINTS, self.seed)


def sequence_layout(dataset: str, cfg: SequenceConfig) -> DatasetLayout:
    tag = f"{cfg.window:g}m_{cfg.spacing:g}" if not cfg.single_scan else f"scan_{cfg.spacing:g}"
    spec = FolderSpec(f"pointcloud_{tag}", f"pointcloud_locations_{tag}.csv")
    return DatasetLayout(dataset, spec, spec)


@dataclass
class SequenceResult:
    path: Path
    submaps: int
    scans: int
    padded: int

    def __str__(self) -> str:
        return (
            f"wrote {self.submaps} submaps from {self.scans} scans to {self.path} "
            f"({self.padded} padded to 4096 by resampling)"
        )


def load_sequence(fmt: str, scans: Path, poses: Path, calib: Path | None, times: Path | None):
    """Scan files, sensor poses in the first sensor's frame (N, 4, 4), timestamps (us) and the
    reader for one scan."""
    scans, poses = Path(scans), Path(poses)
    ext = {"kitti": ".bin", "pcd": ".pcd", "ply": ".ply"}.get(fmt)
    if ext is None:
        raise ValueError(f"unknown sequence format {fmt!r} (kitti, pcd, ply)")
    if not scans.is_dir():
        raise FileNotFoundError(f"{scans}: scan folder not found")
    files = sorted(p for p in scans.iterdir() if p.suffix == ext)
    if not files:
        raise FileNotFoundError(f"{scans}: no {ext} scans")
    mats, stamps = read_poses(poses)
    if len(mats) != len(files):
        raise ValueError(f"{poses}: {len(mats)} poses for {len(files)} scans in {scans}")
    if calib is not None:
        mats = mats @ read_kitti_calib(calib)  # camera poses -> velodyne poses
    mats = np.linalg.inv(mats[0]) @ mats
    if times is not None:
        stamps = np.loadtxt(times, ndmin=1)
        if len(stamps) != len(files):
            raise ValueError(f"{times}: {len(stamps)} times for {len(files)} scans")
    if stamps is None:
        stamps = np.arange(len(files)) * 0.1  # 10 Hz
    reader = {"kitti": read_kitti_scan, "pcd": read_pcd, "ply": read_ply}[fmt]
    return files, mats, np.round(np.asarray(stamps) * 1e6).astype(np.int64), reader


def sequence_windows(mats: np.ndarray, cfg: SequenceConfig) -> list[tuple[int, list[int]]]:
    """(centre scan, scans) of each submap, by distance travelled."""
    xy = mats[:, :2, 3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    out = []
    if cfg.single_scan:
        for c in np.arange(0.0, arc[-1] + 1e-9, cfg.spacing):
            k = int(np.searchsorted(arc, c))
            out.append((k, [k]))
        return out
    for c in np.arange(cfg.window / 2, arc[-1] - cfg.window / 2 + 1e-9, cfg.spacing):
        k = int(np.clip(np.searchsorted(arc, c), 0, len(arc) - 1))
        lo, hi = np.searchsorted(arc, [c - cfg.window / 2, c + cfg.window / 2], side="left")
        out.append((k, list(range(lo, max(hi, lo + 1)))))
    return out


def window_points(files, mats, reader, scans: list[int], cache: dict) -> np.ndarray:
    """The scans of one submap in the first sensor's frame, before preprocessing."""
    parts = []
    for s in scans:
        if s not in cache:
            p = reader(files[s])
            cache[s] = p @ mats[s][:3, :3].T + mats[s][:3, 3]
        parts.append(cache[s])
    return np.concatenate(parts)


def prepare_sequence(
    fmt: str,
    scans: str | os.PathLike,
    poses: str | os.PathLike,
    out: str | os.PathLike,
    dataset: str,
    run: str,
    cfg: SequenceConfig | None = None,
    calib: str | os.PathLike | None = None,
    times: str | os.PathLike | None = None,
) -> SequenceResult:
    """Write out/<dataset>/<run>/<folder>/<timestamp>.bin and its CSV, and a protocol.json whose
    test set has every run of the dataset as database and queries (the whole area)."""
    from transloc3d.data.protocol import dataset_protocol, write_protocol_file

    cfg = cfg or SequenceConfig()
    files, mats, stamps, reader = load_sequence(fmt, scans, poses, calib, times)
    layout = sequence_layout(dataset, cfg)
    out = Path(out)
    existing = dataset_protocol(out, dataset) if (out / dataset / PROTOCOL_FILE).is_file() else None
    if existing is not None and existing.layout != layout:
        raise ValueError(
            f"{out / dataset / PROTOCOL_FILE}: its runs use {existing.layout.test.folder}, "
            f"this one would use {layout.test.folder}: use the same window and spacing"
        )
    pre = cfg.preprocess()
    rng = np.random.default_rng(pre.seed)
    cache: dict[int, np.ndarray] = {}
    padded = 0
    windows = sequence_windows(mats, cfg)
    if not windows:
        raise ValueError(f"{poses}: the trajectory is shorter than one {cfg.window} m window")
    with atomic_dir(out / dataset / run) as tmp:
        names, positions = [], []
        for centre, idx in windows:
            pts = window_points(files, mats, reader, idx, cache)
            for s in [s for s in cache if s < idx[0]]:
                del cache[s]  # windows move forward: earlier scans are not needed again
            try:
                cloud, kept = preprocess_with_count(pts, pre, mats[centre][:2, 3], rng)
            except EmptySubmapError:
                continue
            padded += kept < POINTS
            write_bin(tmp / layout.test.folder / f"{stamps[centre]}.bin", cloud)
            names.append(str(stamps[centre]))
            x, y = mats[centre][:2, 3]
            positions.append((y, x))
        write_locations_csv(tmp / layout.test.csv, names, np.array(positions).reshape(-1, 2))
    runs = sorted(p.name for p in (out / dataset).iterdir() if p.is_dir() and p.name[0] != ".")
    write_protocol_file(
        out / dataset / PROTOCOL_FILE,
        layout,
        (),
        [],
        [{"name": dataset, "runs": runs, "whole_area": True, "neighbour_radius": 25.0}],
    )
    return SequenceResult(out / dataset / run, len(names), len(files), padded)
