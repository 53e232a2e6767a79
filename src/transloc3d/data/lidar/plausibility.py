"""Cheap checks that a sequence's poses mean what the loader assumed: metres, a z-up world,
rotations read in the right order, a trajectory that moves.

Each mistake below writes submaps without a word if nothing looks: poses in millimetres (a
walk becomes kilometres at thousands of m/s), quaternions written w x y z and read x y z w (every
scan turned upside down), a trajectory that never moves. The checks name the figure that looks
wrong; ``ValueError`` for what cannot be right, notes for what is merely odd.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from transloc3d.errors import InputError

#: Above this median speed between scans (m/s, 360 km/h) the poses cannot be metres of a LiDAR
#: carrier; millimetres make a walk thousands of m/s.
MAX_SPEED = 100.0
#: Consecutive poses farther apart than this many times the scans' reach share nothing.
MAX_STEP_OVER_REACH = 4.0
#: Ground tilt (degrees) after turning a scan by its pose: a level world's ground is within a few
#: degrees of horizontal; steep streets reach about 10.
TILT_NOTE, TILT_ERROR = 10.0, 20.0
#: Share of a scan's points below the sensor once turned by its pose: the ground and most
#: returns lie below a LiDAR; a scan turned upside down has most of them above.
UPSIDE_DOWN = 0.35
#: An alternative reading of the poses explains a wrong-looking one when it makes the scans this
#: level: ground within LEVEL degrees, at least half the points below the sensor.
LEVEL = 5.0
#: Scans read for the scan-based checks, evenly spread over the sequence.
SAMPLE_SCANS = 12
#: Total horizontal motion (m) under which a sequence of at least MIN_SCANS_MOVING scans is noted.
MIN_MOTION, MIN_SCANS_MOVING = 1.0, 10

HINT_METRES = "poses must be in metres (millimetres? divide the positions by 1000)"
#: Scan rates (Hz) of rotating and solid-state LiDARs; times implying others are noted.
RATE_RANGE = (2.0, 100.0)


@dataclass(frozen=True)
class Attitude:
    """How level a few scans look once turned by their poses: the median ground tilt (degrees;
    None when no scan showed a ground plane) and the median share of points below the sensor."""

    tilt: float | None
    below: float

    def level(self) -> bool:
        return self.tilt is not None and self.tilt <= LEVEL and self.below >= 0.5


@dataclass(frozen=True)
class ScanSample:
    """What the checks read of a few scans: their indices, reach (the 90th percentile of the
    horizontal range, m), how level they look turned by their poses, and by each alternative
    reading of the poses."""

    index: np.ndarray
    reach: np.ndarray
    attitude: Attitude
    alternatives: dict[str, Attitude]
    measured: int  # scans whose ground plane was found


def ground_tilt_deg(points: np.ndarray, rng: np.random.Generator) -> float | None:
    """The angle between z and the normal of the plane that the lowest points form (RANSAC over
    the lowest 30 % of the points by z, refined by least squares on its inliers); None when no
    plane holds a third of them (no ground in view)."""
    pts = points
    if len(pts) > 20000:
        pts = pts[rng.choice(len(pts), 20000, replace=False)]
    low = pts[pts[:, 2] <= np.quantile(pts[:, 2], 0.3)]
    if len(low) < 50:
        return None
    best = np.zeros(len(low), dtype=bool)
    for _ in range(64):
        a, b, c = low[rng.choice(len(low), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        inliers = np.abs((low - a) @ (n / norm)) < 0.15
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < len(low) / 3:
        return None
    q = low[best] - low[best].mean(0)
    normal = np.linalg.svd(q, full_matrices=False)[2][-1]
    return float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))


def _attitude(scans: list[np.ndarray], mats: list[np.ndarray], rng) -> tuple[Attitude, int]:
    tilts, below = [], []
    for p, m in zip(scans, mats, strict=True):
        turned = p @ m[:3, :3].T
        tilts.append(ground_tilt_deg(turned, rng))
        below.append(float((turned[:, 2] < 0).mean()))
    found = [t for t in tilts if t is not None]
    tilt = float(np.median(found)) if found else None
    return Attitude(tilt, float(np.median(below)) if below else 1.0), len(found)


def sample_scans(
    read: Callable[[int], np.ndarray],
    mats: np.ndarray,
    alternatives: dict[str, np.ndarray] | None = None,
    count: int = SAMPLE_SCANS,
) -> ScanSample:
    """Read ``count`` scans evenly spread over the sequence and measure them (``ScanSample``).
    Scans that cannot be read as points (``ValueError``: empty, no returns) are skipped."""
    n = len(mats)
    index = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    kept, scans = [], []
    for i in index:
        try:
            scans.append(read(int(i)))
        except ValueError:
            continue
        kept.append(int(i))
    reach = np.array([np.quantile(np.linalg.norm(p[:, :2], axis=1), 0.9) for p in scans])
    attitude, measured = _attitude(scans, [mats[i] for i in kept], np.random.default_rng(0))
    alt = {
        name: _attitude(scans, [m[i] for i in kept], np.random.default_rng(0))[0]
        for name, m in (alternatives or {}).items()
    }
    return ScanSample(np.array(kept, dtype=int), reach, attitude, alt, measured)


def check_speed(xyz: np.ndarray, times_s: np.ndarray, where: str) -> None:
    """Refuse poses whose median speed between consecutive scans exceeds ``MAX_SPEED``."""
    dt = np.diff(times_s)
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    ok = dt > 0
    if not ok.any():
        return
    speed = step[ok] / dt[ok]
    median = float(np.median(speed))
    if median > MAX_SPEED:
        raise InputError(
            f"{where}: the poses imply a median speed of {median:.4g} m/s between scans "
            f"(fastest {speed.max():.4g} m/s, {len(xyz)} scans over {times_s[-1] - times_s[0]:.4g}"
            f" s); {HINT_METRES}"
        )


def check_rate(times_s: np.ndarray, where: str) -> list[str]:
    """A note when the scan times imply a rate no LiDAR scans at (``RATE_RANGE``): times that
    are frame numbers (0, 1, 2, ...: 1 Hz) would make loop closure's 30 s window 30 frames."""
    dt = np.diff(times_s)
    dt = dt[dt > 0]
    if not len(dt):
        return []
    rate = 1.0 / float(np.median(dt))
    low, high = RATE_RANGE
    if low <= rate <= high:
        return []
    return [
        f"{where}: the scan times imply {rate:.3g} Hz (a median {1 / rate:.4g} s between scans), "
        f"where LiDARs scan at {low:g}-{high:g} Hz: are the times frame numbers, or in other "
        "units? Loop closure's time window and the speed check read them as seconds"
    ]


def check_motion(xyz: np.ndarray, where: str) -> list[str]:
    """A note when the trajectory barely moves: ``MIN_MOTION`` m over many scans suggests that
    the translations are not where the pose layout expects them."""
    total = float(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1).sum())
    if len(xyz) >= MIN_SCANS_MOVING and total < MIN_MOTION:
        return [
            f"{where}: the poses move only {total:.3g} m in x-y over {len(xyz)} scans: are the "
            "translations in the column the layout expects (KITTI: 4th, 8th and 12th value)?"
        ]
    return []


def check_scans(sample: ScanSample, xyz: np.ndarray, where: str) -> list[str]:
    """Refuse poses that cannot be metres or a z-up world, given what a few scans look like;
    returns notes for what is merely odd (a ground tilted 10-20 degrees, most points above
    the sensor)."""
    notes: list[str] = []
    if len(sample.index) == 0:
        return notes
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    moving = step[step > 1e-6]
    reach = float(np.median(sample.reach))
    if len(moving) and reach > 0 and np.median(moving) > MAX_STEP_OVER_REACH * reach:
        raise InputError(
            f"{where}: consecutive poses are a median {np.median(moving):.4g} m apart while the "
            f"scans reach {reach:.3g} m (90th percentile of their range): {HINT_METRES}"
        )
    att = sample.attitude
    tilted = att.tilt is not None and att.tilt > TILT_NOTE
    upside_down = att.below < UPSIDE_DOWN
    if not (tilted or upside_down):
        return notes
    what = []
    if tilted:
        what.append(
            f"their ground is tilted a median {att.tilt:.0f} degrees from horizontal "
            f"({sample.measured} of {len(sample.index)} scans measured)"
        )
    if upside_down:
        what.append(f"a median {100 * (1 - att.below):.0f} % of their points lie above the sensor")
    what = f"turned by their poses, {' and '.join(what)}"
    fixes = [name for name, alt in sample.alternatives.items() if alt.level()]
    if fixes:
        alt = sample.alternatives[fixes[0]]
        raise InputError(
            f"{where}: {what}; with the {fixes[0]} it is level ({alt.tilt:.0f} degrees, "
            f"{100 * alt.below:.0f} % of the points below the sensor): fix the pose file's order"
        )
    if tilted and att.tilt > TILT_ERROR:
        raise InputError(
            f"{where}: {what}: the poses do not turn the scans into a z-up world (quaternion "
            "order x y z w? poses of another frame than the LiDAR's: --extrinsic?); "
            "--no-checks skips this check"
        )
    notes.append(f"{where}: {what}: a steep slope, an upside-down mount, or poses slightly off")
    return notes
