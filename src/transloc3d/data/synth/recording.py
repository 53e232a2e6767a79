"""A synthetic recording of the city as a robot writes one: raw scans of a rotating LiDAR in its
own frame, one PCD file each (binary_compressed, named by the scan's time in nanoseconds), and
the LiDAR's poses in a TUM file, over several laps of the route (so that places are revisited).

It exercises the own-LiDAR path (`prepare-sequence`, `index`, `loop-closure`) end to end on data
whose ground truth is known, where the benchmark's submaps (accumulated push-broom windows) do
not: each scan faces the heading the vehicle had, as a real recording's does.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from transloc3d.data.synth.city import build_city, densify_route, run_world
from transloc3d.data.synth.generate import make_trajectory, preset_config
from transloc3d.data.synth.sensor import Scene, SensorConfig, cast_chunk
from transloc3d.errors import InputError
from transloc3d.utils.io import atomic_dir

RECORDING_FILE = "recording.json"
T0_NS = 1_700_000_000 * 10**9  # the first scan's time


def _default_sensor() -> SensorConfig:
    # A 32-beam rotating LiDAR (as an HDL-32 or OS1-32): 1 degree azimuth, 50 m range.
    return SensorConfig(
        kind="rotating", beams=32, elevation_deg=(-25.0, 15.0), resolution_deg=1.0,
        max_range=50.0, height=1.8,
    )  # fmt: skip


@dataclass
class RecordingConfig:
    """What a synthetic recording holds: the city of a synthetic preset, laps of its route (each
    with its own lane offset, wander, parked cars and traffic), a scan every ``scan_spacing`` m
    at ``speed`` m/s, and the LiDAR."""

    preset: str = "small"
    seed: int = 0
    laps: int = 2
    scan_spacing: float = 2.0
    speed: float = 8.0
    sensor: SensorConfig = field(default_factory=_default_sensor)

    def __post_init__(self) -> None:
        if self.laps < 1 or not self.scan_spacing > 0 or not self.speed > 0:
            raise InputError(
                f"recording: laps ({self.laps}) >= 1, scan_spacing ({self.scan_spacing}) and "
                f"speed ({self.speed}) > 0 needed"
            )
        if self.sensor.kind != "rotating":
            raise InputError("recording: a scan of one sweep needs a rotating sensor")


@dataclass
class Recording:
    """A written recording: its folder, the scan files (time order), their lap, poses (N, 4, 4)
    and times (ns)."""

    path: Path
    files: list[Path]
    lap: np.ndarray
    poses: np.ndarray
    times_ns: np.ndarray

    @property
    def scans(self) -> Path:
        return self.path / "scans"

    @property
    def poses_file(self) -> Path:
        return self.path / "poses.tum"


def _yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = x, y, z
    return m


def write_recording(cfg: RecordingConfig, out: str | Path, progress: bool = False) -> Recording:
    """Ray-cast the recording into ``out`` (scans/, poses.tum, recording.json), atomically:
    an interrupted run leaves no folder that looks complete."""
    from pypcd4 import Encoding, PointCloud
    from scipy.spatial.transform import Rotation
    from tqdm import tqdm

    synth = preset_config(cfg.preset, seed=cfg.seed)
    city = build_city(synth.city, synth.seed)
    centre = densify_route(city.route, 0.1)
    synth.sensor = replace(cfg.sensor, scan_spacing=cfg.scan_spacing)
    poses, times, laps, stamps = [], [], [], []
    t_lap = 0.0
    with atomic_dir(Path(out)) as tmp:
        (tmp / "scans").mkdir()
        for lap in range(cfg.laps):
            rng = np.random.default_rng([cfg.seed, 7, lap])
            traj, _ = make_trajectory(synth, centre, rng)
            scene = Scene.from_primitives(run_world(city, rng, traj.xy, cfg.speed))
            t = t_lap + traj.arc / cfg.speed
            steps = tqdm(range(len(t)), desc=f"lap {lap + 1}", disable=not progress, leave=False)
            for i in steps:
                sl = slice(i, i + 1)
                hits = cast_chunk(scene, synth.sensor, traj.xy[sl], traj.heading[sl], t[sl], rng)
                m = _yaw_pose(*traj.xy[i], cfg.sensor.height, traj.heading[i])
                local = (hits[:, :3] - m[:3, 3]) @ m[:3, :3]  # world -> sensor frame
                ns = T0_NS + int(round(t[i] * 1e9))
                cloud = PointCloud.from_xyz_points(local.astype(np.float32))
                cloud.save(tmp / "scans" / f"{ns}.pcd", encoding=Encoding.BINARY_COMPRESSED)
                poses.append(m)
                times.append(ns)
                laps.append(lap)
            t_lap = t[-1] + 60.0  # a minute between laps
            stamps.append(len(times))
        quat = Rotation.from_matrix(np.array(poses)[:, :3, :3]).as_quat()
        lines = [
            f"{ns} " + " ".join(f"{v:.9f}" for v in (*m[:3, 3], *q))
            for ns, m, q in zip(times, poses, quat, strict=True)
        ]
        (tmp / "poses.tum").write_text("# t(ns) x y z qx qy qz qw\n" + "\n".join(lines) + "\n")
        doc = {"format": "transloc3d.recording", "version": 1, "config": asdict(cfg)}
        doc["laps"] = [int(n) for n in np.diff([0, *stamps])]
        (tmp / RECORDING_FILE).write_text(json.dumps(doc, indent=2) + "\n")
    path = Path(out)
    return Recording(
        path,
        [path / "scans" / f"{ns}.pcd" for ns in times],
        np.array(laps),
        np.array(poses),
        np.array(times, dtype=np.int64),
    )
