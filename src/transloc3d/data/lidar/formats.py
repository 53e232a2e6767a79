"""Readers of the user's own LiDAR scan files: KITTI .bin, PCD (through pypcd4) and PLY.

Each returns the scan's returns as float32 (N, 3) metres in the sensor's frame; the pose files,
the scans' times and their pairing are in :mod:`transloc3d.data.lidar.poses`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError


class EmptyScanError(InputError):
    """A scan with no return at all: no points, or every point NaN, infinite or (0, 0, 0)."""


def keep_returns(points: np.ndarray, where: str | os.PathLike = "scan") -> np.ndarray:
    """Drop the points that are not returns: non-finite ones and (0, 0, 0), which organised
    clouds (Ouster, many PointCloud2 drivers) use for a beam that saw nothing. A scan with no
    return left raises ``EmptyScanError`` naming ``where`` and what its points were."""
    keep = np.isfinite(points).all(1) & (points != 0).any(1)
    if not keep.any():
        if len(points) == 0:
            raise EmptyScanError(f"{where}: the cloud has no points")
        finite = int(np.isfinite(points).all(1).sum())
        raise EmptyScanError(
            f"{where}: all {len(points)} points are NaN or infinite"
            if finite == 0
            else f"{where}: no returns: {len(points) - finite} of {len(points)} points are NaN "
            f"or infinite and the other {finite} are (0, 0, 0)"
        )
    return points[keep]


def read_kitti_scan(path: str | os.PathLike) -> np.ndarray:
    """A KITTI velodyne scan (float32 x, y, z, reflectance) as (n, 3) float64."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        raise InputError(f"{path}: {len(data)} bytes is not a whole number of float32 x4 points")
    xyz = np.frombuffer(data, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
    return keep_returns(xyz, path)


def _pcd_data_points(path: Path, raw: bytes) -> tuple[int, int]:
    """(points the header claims, points the data holds) of a PCD file: a header and data that
    disagree (a file cut short, or a wrong POINTS) must not pass for a shorter scan."""
    end = raw.find(b"\nDATA ")
    if end < 0:
        raise InputError(f"{path}: not a PCD file (no DATA line)")
    stop = raw.find(b"\n", end + 1)
    stop = len(raw) if stop < 0 else stop + 1
    header: dict[str, list[str]] = {}
    for line in raw[:stop].decode("ascii", "replace").splitlines():
        parts = line.split()
        if parts and not parts[0].startswith("#"):
            header[parts[0].upper()] = parts[1:]
    try:
        claimed = (
            int(header["POINTS"][0])
            if "POINTS" in header
            else (int(header["WIDTH"][0]) * int(header["HEIGHT"][0]))
        )
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(header["SIZE"]))]
        row = sum(int(z) * c for z, c in zip(header["SIZE"], counts, strict=True))
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"{path}: malformed PCD header ({exc})") from None
    data = raw[stop:]
    if kind == "ascii":
        return claimed, sum(1 for line in data.splitlines() if line.strip())
    if kind == "binary":
        extra = len(data) - claimed * row
        held = len(data) // row if row else 0
        return claimed, claimed if 0 <= extra <= 1 and data[
            claimed * row :
        ].strip() == b"" else held
    if kind == "binary_compressed":
        if len(data) < 8:
            return claimed, 0
        compressed, uncompressed = np.frombuffer(data[:8], "<u4")
        if len(data) - 8 < compressed:
            return claimed, 0
        return claimed, int(uncompressed) // row if row else 0
    raise InputError(f"{path}: unknown PCD DATA {kind!r}")


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """x, y, z of a PCD file (DATA ascii, binary or binary_compressed) as (n, 3) float64. A
    header whose point count differs from what the data holds is refused, with both counts."""
    from pypcd4 import PointCloud

    path = Path(path)
    claimed, held = _pcd_data_points(path, path.read_bytes())
    if claimed != held:
        raise InputError(
            f"{path}: the PCD header claims {claimed} points, the data holds {held} "
            f"({'cut short' if held < claimed else 'more than the header says'})"
        )
    try:
        cloud = PointCloud.from_path(path)
    except Exception as exc:  # pypcd4 raises several types; the file name is what the user needs
        raise InputError(f"{path}: cannot read PCD: {exc}") from exc
    missing = [a for a in "xyz" if a not in cloud.fields]
    if missing:
        raise InputError(f"{path}: PCD fields {list(cloud.fields)} lack {', '.join(missing)}")
    xyz = np.asarray(cloud.numpy(("x", "y", "z")), dtype=np.float64).reshape(-1, 3)
    return keep_returns(xyz, path)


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
        raise InputError(f"{path}: not a PLY file")
    body = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", "replace").splitlines()
    fmt, n, props, in_vertex, first, elements = None, 0, [], False, None, 0
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            first = first or parts[1]
            elements += 1
            if in_vertex:
                n = int(parts[2])
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise InputError(f"{path}: list properties on vertices are not supported")
            if parts[1] not in _PLY_TYPES:
                raise InputError(f"{path}: unknown PLY property type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if first != "vertex" or not {"x", "y", "z"} <= {p for p, _ in props}:
        raise InputError(f"{path}: PLY needs a first element 'vertex' with x, y, z")
    only_vertices = elements == 1  # then the data holds vertices and nothing else
    names = [p for p, _ in props]
    if fmt == "ascii":
        data = [line for line in raw[body:].decode().splitlines() if line.strip()]
        if len(data) < n or (only_vertices and len(data) > n):
            raise InputError(
                f"{path}: the PLY header claims {n} vertices, the data holds {len(data)}"
            )
        rows = np.loadtxt(data[:n], ndmin=2)
        return keep_returns(rows[:, [names.index(a) for a in "xyz"]].astype(np.float64), path)
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if order is None:
        raise InputError(f"{path}: unknown PLY format {fmt!r}")
    dtype = np.dtype([(p, order + t) for p, t in props])
    if len(raw) - body < n * dtype.itemsize or (
        only_vertices and (len(raw) - body) // dtype.itemsize > n
    ):
        raise InputError(
            f"{path}: the PLY header claims {n} vertices ({n * dtype.itemsize} bytes), the data "
            f"holds {(len(raw) - body) // dtype.itemsize} ({len(raw) - body} bytes)"
        )
    rec = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
    return keep_returns(np.stack([rec[a] for a in "xyz"], 1).astype(np.float64), path)


#: Suffixes of the cloud files a query may be: benchmark submaps or KITTI scans, PCD, PLY.
CLOUD_SUFFIXES = (".bin", ".pcd", ".ply")


def cloud_format(path: str | os.PathLike, fmt: str = "auto") -> str:
    """The format of a cloud file: ``fmt``, or for ``auto`` its suffix (a .bin of exactly one
    benchmark submap's bytes is a prepared ``submap``, another .bin a ``kitti`` scan)."""
    from transloc3d.data.benchmark.files import BIN_BYTES

    if fmt != "auto":
        return fmt
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return "submap" if path.stat().st_size == BIN_BYTES else "kitti"
    if suffix in (".pcd", ".ply"):
        return suffix[1:]
    raise InputError(f"{path}: unknown cloud format (expected {', '.join(CLOUD_SUFFIXES)})")


def read_cloud(path: str | os.PathLike, fmt: str = "auto") -> tuple[np.ndarray, bool]:
    """(points, prepared) of one cloud file: a benchmark submap (prepared, in [-1, 1]) or a raw
    scan in metres in its sensor frame (KITTI .bin, PCD, PLY); see :func:`cloud_format`."""
    from transloc3d.data.benchmark.files import read_bin

    fmt = cloud_format(path, fmt)
    if fmt == "submap":
        return read_bin(path), True
    if fmt not in SCAN_READERS:
        raise InputError(f"{path}: unknown cloud format {fmt!r}")
    return SCAN_READERS[fmt][1](path), False


SCAN_READERS = {
    "kitti": (".bin", read_kitti_scan),
    "pcd": (".pcd", read_pcd),
    "ply": (".ply", read_ply),
}
