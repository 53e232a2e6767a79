"""Pose files (KITTI, 4 x 4 on one line or on four, TUM), the order and times of scans from their
file names, and the pairing of scans with poses by timestamp.

Times are integer nanoseconds throughout; they are parsed from text exactly (``Decimal``), since a
float64 holds a 2020s Unix time only to about 0.2 us. A time is read the same way wherever it is
written (a file name, a TUM line, times.txt): decimal seconds, or an integer of seconds, ms, us
or ns told apart by its number of digits.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError

# --- scan names --------------------------------------------------------------------------------

# A trailing number, optionally "<seconds>.<fraction>" or "<seconds>_<nanoseconds>" (9 digits).
_SEC_NSEC = re.compile(r"^(?P<prefix>.*?)(?P<sec>\d+)_(?P<nsec>\d{9})$")
_NUMBER = re.compile(r"^(?P<prefix>.*?)(?P<int>\d+)(?:\.(?P<frac>\d+))?$")
# Digits of a Unix time after 2001 in each unit: seconds, ms, us, ns.
_EPOCH_DIGITS = {10: 10**9, 13: 10**6, 16: 10**3, 19: 1}
_INT64_MAX = 2**63 - 1


def _integer_time_ns(digits: str) -> int:
    """An integer time by its number of digits: up to 10 seconds (a Unix time, or seconds from
    the start), 13 ms, 16 us, 19 ns since 1970; other lengths are ambiguous and refused."""
    if len(digits.lstrip("0")) <= 10:
        return int(digits) * 10**9
    if len(digits) in _EPOCH_DIGITS:
        return int(digits) * _EPOCH_DIGITS[len(digits)]
    raise InputError(
        f"{digits!r}: an integer time of {len(digits)} digits is neither seconds (up to 10 "
        "digits) nor a Unix time in ms, us or ns (13, 16 or 19 digits)"
    )


def time_to_ns(text: str) -> int:
    """A time written as text, as integer ns: decimal seconds ("1571647000.123456789", "0.5",
    "1.5e-1") or an integer of s, ms, us or ns (``_integer_time_ns``); refused naming the text
    when it is none of these, negative, or beyond int64 nanoseconds (about the year 2262)."""
    t = text.strip()
    if t.isdigit():
        ns = _integer_time_ns(t)
    else:
        try:
            ns = int(Decimal(t) * 10**9)
        except (InvalidOperation, ValueError, OverflowError) as exc:
            raise InputError(f"{text!r} is not a time (seconds, or integer s/ms/us/ns)") from exc
    if not 0 <= ns <= _INT64_MAX:
        raise InputError(
            f"{text!r}: {'negative' if ns < 0 else 'beyond the year 2262 in nanoseconds'}; times "
            "are seconds (decimal) or an integer of s, ms, us or ns since 1970"
        )
    return ns


@dataclass(frozen=True)
class ScanNames:
    """Scan files in time order; their times (ns) when the names are timestamps, else the index
    each name carries (KITTI's frame numbers)."""

    files: list[Path]
    times_ns: np.ndarray | None
    kind: str  # "index" or "timestamp"
    numbers: np.ndarray | None = None  # (N,) int64 indices of index names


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
        return m["prefix"], "timestamp", time_to_ns(f"{digits}.{m['frac']}")
    if len(digits) > 1 and digits[0] == "0" or len(digits) <= 9:
        return m["prefix"], "index", int(digits)  # a zero-padded or short number counts scans
    if len(digits) in _EPOCH_DIGITS:
        return m["prefix"], "timestamp", _integer_time_ns(digits)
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
        raise InputError(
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
        raise InputError(f"{where}: mixed scan names, cannot order them: {desc}")
    parsed.sort(key=lambda x: x[0][2])
    for (a, fa), (b, fb) in zip(parsed, parsed[1:], strict=False):
        if a[2] == b[2]:
            raise InputError(f"{where}: {fa.name} and {fb.name} have the same number")
    kind = parsed[0][0][1]
    values = np.array([v for (_, _, v), _ in parsed], dtype=np.int64)
    files = [f for _, f in parsed]
    if kind == "timestamp":
        return ScanNames(files, values, kind)
    return ScanNames(files, None, kind, values)


# --- poses -------------------------------------------------------------------------------------


def quaternion_poses(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from positions and (x, y, z, w) quaternions (normalised here)."""
    from scipy.spatial.transform import Rotation

    m = np.tile(np.eye(4), (len(xyz), 1, 1))
    m[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    m[:, :3, 3] = xyz
    return m


def pose_from_values(values, where: str) -> np.ndarray:
    """A (4, 4) pose from 7 numbers x y z qx qy qz qw (as --extrinsic and --pose take them);
    refused naming ``where`` unless they are 7 finite numbers with a non-zero quaternion."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.shape != (7,) or not np.isfinite(v).all() or not np.linalg.norm(v[3:]) > 0:
        raise InputError(
            f"{where}: expected 7 finite numbers x y z qx qy qz qw, got {list(values)}"
        )
    return quaternion_poses(v[None, :3], v[None, 3:])[0]


@dataclass(frozen=True)
class PoseFile:
    """Poses read from a text file: (N, 4, 4), their times (ns) for TUM, the layout, and for
    TUM the quaternions as written (x, y, z, w), which the plausibility checks re-read."""

    mats: np.ndarray
    times_ns: np.ndarray | None
    layout: str  # "kitti" (12 values), "matrix" (16 on a line), "matrix4" (4 lines of 4), "tum"
    quats: np.ndarray | None = None

    def alternatives(self) -> dict[str, np.ndarray]:
        """Other readings of the same file that a plausible mistake would call for (name ->
        (N, 4, 4)): TUM quaternions written w x y z, read here as x y z w."""
        if self.quats is None:
            return {}
        wxyz = self.quats[:, [1, 2, 3, 0]]
        return {"quaternions read as w x y z": quaternion_poses(self.mats[:, :3, 3], wxyz)}


_LAYOUTS = {12: "kitti", 16: "matrix", 8: "tum", 4: "matrix4"}
_ROTATION_TOLERANCE = 1e-3  # |R^T R - I|: KITTI's poses are orthonormal to about 1e-6


def _pose_lines(path: Path):
    """(line number, tokens) of the data lines; ``#`` comments and blank lines skipped."""
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            yield lineno, line.replace(",", " ").split()


def _check_rotation(path: Path, lineno: int, r: np.ndarray) -> None:
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > _ROTATION_TOLERANCE or np.linalg.det(r) < 0:
        raise InputError(
            f"{path}: line {lineno}: the pose's 3 x 3 part is not a rotation (|R^T R - I| = "
            f"{err:.3g}, det {np.linalg.det(r):.3g}); matrices are read row by row: a file "
            "written column by column (column-major) has to be transposed"
        )


def read_poses(path: str | os.PathLike) -> PoseFile:
    """A poses file: one pose per line of 12 values (KITTI 3 x 4, row-major), 16 (4 x 4) or 8
    (TUM: time x y z qx qy qz qw, the time as ``time_to_ns`` reads it), or one 4 x 4 matrix per
    four lines of 4 values; every pose the same layout; ``#`` comments and blank lines skipped.
    Matrices whose 3 x 3 part is not a rotation (a column-major file read row by row) are
    refused naming the line."""
    path = Path(path)
    lines = list(_pose_lines(path))
    if not lines:
        raise InputError(f"{path}: no poses")
    rows, times, layout, starts = [], [], None, []
    for lineno, tokens in lines:
        this = _LAYOUTS.get(len(tokens))
        if this is None:
            raise InputError(
                f"{path}: line {lineno}: {len(tokens)} values (expected 12, 16, 8 or 4)"
            )
        if layout is not None and this != layout:
            raise InputError(f"{path}: line {lineno}: {len(tokens)} values, earlier lines {layout}")
        layout = this
        try:
            if this == "tum":
                times.append(time_to_ns(tokens[0]))
            v = np.array([float(x) for x in tokens])
        except ValueError as exc:
            raise InputError(f"{path}: line {lineno}: {exc}") from exc
        if not np.isfinite(v).all():
            raise InputError(f"{path}: line {lineno}: non-finite pose")
        if this == "tum" and not np.linalg.norm(v[4:]) > 0:
            raise InputError(f"{path}: line {lineno}: zero quaternion")
        rows.append(v)
        starts.append(lineno)
    v = np.stack(rows)
    if layout == "tum":
        mats = quaternion_poses(v[:, 1:4], v[:, 4:])
        return PoseFile(mats, np.array(times, np.int64), layout, v[:, 4:].copy())
    if layout == "matrix4":
        if len(v) % 4:
            raise InputError(
                f"{path}: {len(v)} lines of 4 values: 4 x 4 poses take four lines each"
            )
        v, starts = v.reshape(-1, 16), starts[::4]
    for lineno, row in zip(starts, v, strict=True):
        if layout != "kitti" and not np.allclose(row[12:], [0, 0, 0, 1]):
            raise InputError(f"{path}: line {lineno}: last row of a 4 x 4 pose is not 0 0 0 1")
        _check_rotation(path, lineno, row[:12].reshape(3, 4)[:, :3])
    mats = np.tile(np.eye(4), (len(v), 1, 1))
    mats[:, :3] = v[:, :12].reshape(-1, 3, 4)
    return PoseFile(mats, None, layout)


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """The 4 x 4 velodyne-to-camera transform ``Tr`` of a KITTI calib.txt."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Tr:"):
            vals = line.split()[1:]
            if len(vals) != 12:
                raise InputError(f"{path}: 'Tr:' has {len(vals)} values, expected 12")
            m = np.eye(4)
            m[:3] = np.array([float(x) for x in vals]).reshape(3, 4)
            return m
    raise InputError(f"{path}: no 'Tr:' line (velodyne to camera)")


def read_times(path: str | os.PathLike) -> np.ndarray:
    """One time a line (KITTI times.txt: seconds; any form ``time_to_ns`` reads) as integer ns."""
    path = Path(path)
    out = []
    for lineno, tokens in _pose_lines(path):
        try:
            out.append(time_to_ns(tokens[0]))
        except ValueError as exc:
            raise InputError(f"{path}: line {lineno}: {exc}") from exc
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
