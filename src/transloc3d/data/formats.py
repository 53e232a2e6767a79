"""Readers for the user's own LiDAR: scan files (KITTI .bin, PCD through pypcd4, PLY), pose files
(KITTI, 4 x 4, TUM), the order and times of scans from their file names, and matching scans to
poses by timestamp.

Times are integer nanoseconds throughout; they are parsed from text exactly (``Decimal``), since a
float64 holds a 2020s Unix time only to about 0.2 us.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

# --- scans -------------------------------------------------------------------------------------


def keep_returns(points: np.ndarray) -> np.ndarray:
    """Drop the points that are not returns: non-finite ones and (0, 0, 0), which organised
    clouds (Ouster, many PointCloud2 drivers) use for a beam that saw nothing."""
    return points[np.isfinite(points).all(1) & (points != 0).any(1)]


def read_kitti_scan(path: str | os.PathLike) -> np.ndarray:
    """A KITTI velodyne scan (float32 x, y, z, reflectance) as (n, 3) float64."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        raise ValueError(f"{path}: {len(data)} bytes is not a whole number of float32 x4 points")
    return keep_returns(np.frombuffer(data, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64))


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """x, y, z of a PCD file (DATA ascii, binary or binary_compressed) as (n, 3) float64."""
    from pypcd4 import PointCloud

    try:
        cloud = PointCloud.from_path(Path(path))
    except Exception as exc:  # pypcd4 raises several types; the file name is what the user needs
        raise ValueError(f"{path}: cannot read PCD: {exc}") from exc
    missing = [a for a in "xyz" if a not in cloud.fields]
    if missing:
        raise ValueError(f"{path}: PCD fields {list(cloud.fields)} lack {', '.join(missing)}")
    return keep_returns(np.asarray(cloud.numpy(("x", "y", "z")), dtype=np.float64).reshape(-1, 3))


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
            if parts[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unknown PLY property type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if first != "vertex" or not {"x", "y", "z"} <= {p for p, _ in props}:
        raise ValueError(f"{path}: PLY needs a first element 'vertex' with x, y, z")
    names = [p for p, _ in props]
    if fmt == "ascii":
        rows = np.loadtxt(raw[body:].decode().splitlines()[:n], ndmin=2)
        return keep_returns(rows[:, [names.index(a) for a in "xyz"]].astype(np.float64))
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if order is None:
        raise ValueError(f"{path}: unknown PLY format {fmt!r}")
    dtype = np.dtype([(p, order + t) for p, t in props])
    if len(raw) - body < n * dtype.itemsize:
        raise ValueError(f"{path}: truncated PLY: {n} vertices need {n * dtype.itemsize} bytes")
    rec = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
    return keep_returns(np.stack([rec[a] for a in "xyz"], 1).astype(np.float64))


SCAN_READERS = {
    "kitti": (".bin", read_kitti_scan),
    "pcd": (".pcd", read_pcd),
    "ply": (".ply", read_ply),
}


# --- scan names --------------------------------------------------------------------------------

# A trailing number, optionally "<seconds>.<fraction>" or "<seconds>_<nanoseconds>" (9 digits).
_SEC_NSEC = re.compile(r"^(?P<prefix>.*?)(?P<sec>\d+)_(?P<nsec>\d{9})$")
_NUMBER = re.compile(r"^(?P<prefix>.*?)(?P<int>\d+)(?:\.(?P<frac>\d+))?$")
# Digits of a Unix time after 2001 in each unit: seconds, ms, us, ns.
_EPOCH_DIGITS = {10: 10**9, 13: 10**6, 16: 10**3, 19: 1}


@dataclass(frozen=True)
class ScanNames:
    """Scan files in time order, and their times (ns) when the names are timestamps."""

    files: list[Path]
    times_ns: np.ndarray | None
    kind: str  # "index" or "timestamp"


def _classify(stem: str) -> tuple[str, str, int]:
    """(prefix, kind, value): value is an index, or a time in ns."""
    m = _SEC_NSEC.match(stem)
    if m:
        return m["prefix"], "timestamp", int(m["sec"]) * 10**9 + int(m["nsec"])
    m = _NUMBER.match(stem)
    if not m:
        raise KeyError("no number at the end of the name")
    digits = m["int"]
    if m["frac"] is not None:  # decimal seconds
        return m["prefix"], "timestamp", int(Decimal(f"{digits}.{m['frac']}") * 10**9)
    if len(digits) > 1 and digits[0] == "0" or len(digits) <= 9:
        return m["prefix"], "index", int(digits)  # a zero-padded or short number counts scans
    if len(digits) in _EPOCH_DIGITS:
        return m["prefix"], "timestamp", int(digits) * _EPOCH_DIGITS[len(digits)]
    raise KeyError(
        f"{len(digits)} digits is neither an index (up to 9 digits, or zero-padded) nor a Unix "
        "time in s, ms, us or ns (10, 13, 16 or 19 digits)"
    )


def order_scans(files: list[Path], where: str | os.PathLike) -> ScanNames:
    """Sort scan files by the number in their names (numeric, not lexicographic: ``full2`` before
    ``full10``). Names that are timestamps (``1571647000.123456``, ``1571647000123456789``,
    ``cloud_1571647000_123456789``) also give the scan times. Names without a trailing number,
    mixed prefixes or kinds, and two names with the same number are refused."""
    parsed, bad = [], []
    for f in files:
        try:
            parsed.append((_classify(f.stem), f))
        except KeyError as exc:
            bad.append(f"{f.name} ({exc.args[0]})")
    if bad:
        raise ValueError(
            f"{where}: cannot order scans by name: {'; '.join(bad[:5])}"
            + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        )
    groups: dict[tuple[str, str], list[str]] = {}
    for (prefix, kind, _), f in parsed:
        groups.setdefault((prefix, kind), []).append(f.name)
    if len(groups) > 1:
        desc = ", ".join(
            f"{len(v)} {kind} names with prefix {prefix!r} (e.g. {v[0]})"
            for (prefix, kind), v in groups.items()
        )
        raise ValueError(f"{where}: mixed scan names, cannot order them: {desc}")
    parsed.sort(key=lambda x: x[0][2])
    for (a, fa), (b, fb) in zip(parsed, parsed[1:], strict=False):
        if a[2] == b[2]:
            raise ValueError(f"{where}: {fa.name} and {fb.name} have the same number")
    kind = parsed[0][0][1]
    times = (
        np.array([v for (_, _, v), _ in parsed], dtype=np.int64) if kind == "timestamp" else None
    )
    return ScanNames([f for _, f in parsed], times, kind)


# --- poses -------------------------------------------------------------------------------------


def seconds_to_ns(text: str) -> int:
    """A time in seconds written as text ("1571647000.123456789", "1.5e-1") as integer ns."""
    try:
        return int(Decimal(text) * 10**9)
    except InvalidOperation as exc:
        raise ValueError(f"{text!r} is not a time in seconds") from exc


def quaternion_poses(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from positions and (x, y, z, w) quaternions (normalised here)."""
    from scipy.spatial.transform import Rotation

    m = np.tile(np.eye(4), (len(xyz), 1, 1))
    m[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    m[:, :3, 3] = xyz
    return m


@dataclass(frozen=True)
class PoseFile:
    """Poses read from a text file: (N, 4, 4), their times (ns) for TUM, and the layout."""

    mats: np.ndarray
    times_ns: np.ndarray | None
    layout: str  # "kitti" (12 values), "matrix" (16) or "tum" (8)


_LAYOUTS = {12: "kitti", 16: "matrix", 8: "tum"}


def read_poses(path: str | os.PathLike) -> PoseFile:
    """A poses file, one pose per line: 12 values (KITTI 3 x 4, row-major), 16 (4 x 4) or 8 (TUM:
    time x y z qx qy qz qw); every line the same layout; ``#`` comments and blank lines skipped."""
    path = Path(path)
    rows, times, layout = [], [], None
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tokens = line.replace(",", " ").split()
        this = _LAYOUTS.get(len(tokens))
        if this is None:
            raise ValueError(f"{path}: line {lineno}: {len(tokens)} values (expected 12, 16 or 8)")
        if layout is not None and this != layout:
            raise ValueError(f"{path}: line {lineno}: {len(tokens)} values, earlier lines {layout}")
        layout = this
        try:
            v = np.array([float(x) for x in tokens])
            if this == "tum":
                times.append(seconds_to_ns(tokens[0]))
        except ValueError as exc:
            raise ValueError(f"{path}: line {lineno}: {exc}") from exc
        if not np.isfinite(v).all():
            raise ValueError(f"{path}: line {lineno}: non-finite pose")
        if this == "tum" and not np.linalg.norm(v[4:]) > 0:
            raise ValueError(f"{path}: line {lineno}: zero quaternion")
        if this == "matrix" and not np.allclose(v[12:], [0, 0, 0, 1]):
            raise ValueError(f"{path}: line {lineno}: last row of a 4 x 4 pose is not 0 0 0 1")
        rows.append(v)
    if not rows:
        raise ValueError(f"{path}: no poses")
    v = np.stack(rows)
    if layout == "tum":
        return PoseFile(quaternion_poses(v[:, 1:4], v[:, 4:]), np.array(times, np.int64), layout)
    mats = np.tile(np.eye(4), (len(v), 1, 1))
    mats[:, :3] = v[:, :12].reshape(-1, 3, 4)
    return PoseFile(mats, None, layout)


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """The 4 x 4 velodyne-to-camera transform ``Tr`` of a KITTI calib.txt."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Tr:"):
            vals = line.split()[1:]
            if len(vals) != 12:
                raise ValueError(f"{path}: 'Tr:' has {len(vals)} values, expected 12")
            m = np.eye(4)
            m[:3] = np.array([float(x) for x in vals]).reshape(3, 4)
            return m
    raise ValueError(f"{path}: no 'Tr:' line (velodyne to camera)")


def read_times(path: str | os.PathLike) -> np.ndarray:
    """One time in seconds per line (KITTI times.txt) as integer ns."""
    path = Path(path)
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            try:
                out.append(seconds_to_ns(line.split()[0]))
            except ValueError as exc:
                raise ValueError(f"{path}: line {lineno}: {exc}") from exc
    return np.array(out, dtype=np.int64)


# --- scans to poses by time --------------------------------------------------------------------


@dataclass(frozen=True)
class PoseMatch:
    """Poses at the scans' times; ``ok[i]`` is False for a scan with no pose (``mats[i]`` then
    undefined)."""

    mats: np.ndarray
    ok: np.ndarray
    gap_ns: np.ndarray  # to the nearest pose


def poses_at(pose_ns: np.ndarray, poses: np.ndarray, scan_ns: np.ndarray, tol_ns: int) -> PoseMatch:
    """Each scan's pose: interpolated (linear position, spherical rotation) between the poses just
    before and after it when both are within ``tol_ns``; the nearer one when only it is; none when
    no pose is within ``tol_ns``."""
    from scipy.spatial.transform import Rotation

    order = np.argsort(pose_ns, kind="stable")
    pt, pm = np.asarray(pose_ns, np.int64)[order], poses[order]
    t = np.asarray(scan_ns, np.int64)
    after = np.searchsorted(pt, t, side="left")  # first pose at or after the scan
    before = after - 1
    has_a, has_b = after < len(pt), before >= 0
    da = np.where(has_a, pt[np.minimum(after, len(pt) - 1)] - t, np.iinfo(np.int64).max)
    db = np.where(has_b, t - pt[np.maximum(before, 0)], np.iinfo(np.int64).max)
    ok_a, ok_b = da <= tol_ns, db <= tol_ns
    mats = np.tile(np.eye(4), (len(t), 1, 1))
    use_a = ok_a & ((da <= db) | ~ok_b)
    mats[use_a] = pm[after[use_a]]
    mats[ok_b & ~use_a] = pm[before[ok_b & ~use_a]]
    both = ok_a & ok_b & (da > 0)
    if both.any():
        i, j = before[both], after[both]
        w = (db[both] / (da[both] + db[both]))[:, None]
        mats[both, :3, 3] = (1 - w) * pm[i, :3, 3] + w * pm[j, :3, 3]
        ra, rb = Rotation.from_matrix(pm[i, :3, :3]), Rotation.from_matrix(pm[j, :3, :3])
        step = (ra.inv() * rb).as_rotvec()  # the shortest rotation from a to b
        mats[both, :3, :3] = (ra * Rotation.from_rotvec(w * step)).as_matrix()
    return PoseMatch(mats, ok_a | ok_b, np.minimum(da, db))
