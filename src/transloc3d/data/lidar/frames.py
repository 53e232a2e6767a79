"""The frame a submap is expressed in, and how a scan gets there.

A network that is not invariant to heading sees a different cloud when a place is turned, so a
query must be expressed in the same frame as the database it is compared with. A *frame
convention* says which, for database entries and queries alike:

- ``sensor`` (the default): each submap in the frame of its own central scan, as LoGG3D-Net and
  OverlapTransformer evaluate loop closure on KITTI. A raw scan as the LiDAR delivers it already
  is in this frame: queries need no pose.
- ``world``: each submap in the axes of the world the poses are given in, with its origin at the
  central scan. A query must come with the rotation of its pose (odometry, a heading): the scan
  is turned by it, exactly as the central scan of a database submap is.

Both put the origin at the central scan, so the crop box is centred on the sensor in either.
The translation of a query's pose is never needed.

Datasets, indexes and checkpoints record the convention (``SubmapPreprocess.frame``); files
written before it was recorded were made in ``world`` axes (``LEGACY_FRAME``).
"""

from __future__ import annotations

import numpy as np

from transloc3d.errors import InputError

SENSOR = "sensor"
WORLD = "world"
FRAMES = (SENSOR, WORLD)
#: The frame of datasets and indexes that predate the recorded convention.
LEGACY_FRAME = WORLD

DESCRIPTIONS = {
    SENSOR: "sensor: each submap in the frame of its own central scan (raw queries need no pose)",
    WORLD: "world: each submap in the world's axes, origin at its central scan (raw queries "
    "need their pose's rotation)",
}


class FrameError(InputError):
    """A scan cannot be brought into the frame of its database (a missing or invalid pose)."""


def check_frame(frame: str, where: str = "frame") -> str:
    """``frame`` if it is a known convention, else a ValueError naming ``where``."""
    if frame not in FRAMES:
        raise InputError(f"{where}: unknown frame convention {frame!r} ({', '.join(FRAMES)})")
    return frame


def describe_frame(frame: str) -> str:
    """One line for the terminal saying what ``frame`` means."""
    return DESCRIPTIONS[check_frame(frame)]


def pose_rotation(pose, where: str = "pose") -> np.ndarray:
    """The (3, 3) rotation of a pose given as a (4, 4) or (3, 4) matrix or a (3, 3) rotation,
    sensor to world; refused (naming ``where``) when it is not a finite proper rotation."""
    m = np.asarray(pose, dtype=np.float64)
    if m.shape not in ((4, 4), (3, 4), (3, 3)):
        raise FrameError(f"{where}: expected a 4 x 4, 3 x 4 or 3 x 3 pose, got shape {m.shape}")
    r = m[:3, :3]
    if not np.isfinite(r).all():
        raise FrameError(f"{where}: the pose is not finite")
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(r) < 0:
        raise FrameError(
            f"{where}: the pose's 3 x 3 part is not a rotation (|R^T R - I| = {err:.3g}, "
            f"det {np.linalg.det(r):.3g})"
        )
    return r


def scan_to_frame(points: np.ndarray, frame: str, pose=None, where: str = "scan") -> np.ndarray:
    """A scan (n, 3) in its sensor frame, expressed in the submap frame of ``frame`` with the
    scan as the central one: itself for ``sensor`` (``pose`` is not used), turned by the pose's
    rotation for ``world`` (``pose`` required). Database submaps and queries both go through
    this function, so a scan that is in the database gives exactly its submap again."""
    if check_frame(frame) == SENSOR:
        return points
    if pose is None:
        raise FrameError(
            f"{where}: the database is in the world frame ({describe_frame(WORLD)}): pass the "
            "scan's pose (its rotation, sensor to world), or build the database with "
            "--frame sensor"
        )
    return points @ pose_rotation(pose, where).T


def relative_transform(mats: np.ndarray, centre: int, scan: int, frame: str):
    """(A, b) that take the points of ``scan`` (sensor frame) into the submap frame of the
    submap centred on ``centre``: ``p @ A.T + b``. ``mats``: (N, 4, 4) sensor-to-world poses."""
    rc, tc = mats[centre][:3, :3], mats[centre][:3, 3]
    rs, ts = mats[scan][:3, :3], mats[scan][:3, 3]
    if check_frame(frame) == SENSOR:
        return rc.T @ rs, rc.T @ (ts - tc)
    return rs, ts - tc
