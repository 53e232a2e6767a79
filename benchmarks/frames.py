"""Raw scans recognised in the frame of their database: top-1 errors of raw queries against a
database of single-scan submaps, per frame convention, on a synthetic recording with revisits.

python benchmarks/frames.py --checkpoint CKPT [CKPT ...] [--work out/frames]

The recording (transloc3d.data.synth.recording): two laps of the `small` city's route, a
32-beam rotating LiDAR scan every 2 m, written as a robot writes one (binary_compressed PCD
named by nanosecond times, TUM poses). The database: every scan of lap 1, one submap each,
through `prepare-sequence --single-scan` and `index build --sequence`. The queries are raw
scans as the LiDAR gave them, through `PlaceRecognizer.query`: every 10th scan of lap 1 (each
is itself in the database) and every 5th of lap 2 (a revisit, 1-2 m off lap 1's path).

Cases:
- ``world, raw``: a world-frame database queried with raw scans, which is what every query did
  before the frame convention was recorded (the query is passed the identity rotation);
- ``world, pose``: the same database, each query turned by its pose's rotation;
- ``sensor, raw``: a sensor-frame database (the default), raw queries.

Per case and query set: the median top-1 error in metres (distance between the query's and the
top-1 entry's positions), the share within 3 m and 5 m, and for lap 1 the share that found
themselves. Writes benchmarks/results/frames.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, write_json  # noqa: E402

CASES = (("world", "raw"), ("world", "pose"), ("sensor", "raw"))


def _recording(work: Path):
    """The recording under work/recording (written once), and a folder of lap 1's scans."""
    from transloc3d.data.synth.recording import RECORDING_FILE, RecordingConfig, write_recording
    from transloc3d.utils.io import atomic_dir

    path = work / "recording"
    cfg = RecordingConfig()
    if not (path / RECORDING_FILE).is_file():
        t = time.perf_counter()
        write_recording(cfg, path, progress=True)
        print(f"recording written in {time.perf_counter() - t:.0f} s")
    rec = _read_recording(path)
    lap1 = work / "lap1"
    if not lap1.is_dir():
        with atomic_dir(lap1) as tmp:
            for f in np.array(rec["files"])[rec["lap"] == 0]:
                (tmp / f.name).symlink_to(f.resolve())
    return cfg, rec, lap1


def _read_recording(path: Path) -> dict:
    from transloc3d.data.lidar.poses import read_poses

    pf = read_poses(path / "poses.tum")
    files = sorted((path / "scans").glob("*.pcd"), key=lambda f: int(f.stem))
    laps = json.loads((path / "recording.json").read_text())["laps"]
    lap = np.repeat(np.arange(len(laps)), laps)
    if len(files) != len(pf.mats) or len(lap) != len(files):
        raise ValueError(f"{path}: {len(files)} scans, {len(pf.mats)} poses, laps {laps}")
    return {"files": files, "poses": pf.mats, "lap": lap}


def _database(work: Path, lap1: Path, poses: Path, frame: str, ckpt: Path) -> Path:
    """Lap 1 prepared in ``frame`` (one submap per scan) and indexed with ``ckpt``, through the
    command line a user runs."""
    from transloc3d.cli import main

    out = work / f"prepared_{frame}"
    if not (out / "rec" / "sequence.json").is_file():
        argv = ["prepare-sequence", "--format", "pcd", "--scans", str(lap1), "--poses", str(poses)]
        argv += ["--out", str(out), "--dataset", "rec", "--run", "lap1", "--single-scan"]
        if main([*argv, "--frame", frame]) != 0:
            raise SystemExit(f"prepare-sequence failed for {frame}")
    index = work / f"{ckpt.parent.name}_{frame}.npz"
    argv = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(out / "rec")]
    if main([*argv, "--out", str(index), "--quiet"]) != 0:
        raise SystemExit(f"index build failed for {frame}")
    return index


def _stats(errors: np.ndarray, selves: np.ndarray | None, distances: np.ndarray) -> dict:
    row = {
        "queries": int(len(errors)),
        "median_error_m": float(np.median(errors)),
        "within_3m": int((errors <= 3).sum()),
        "within_5m": int((errors <= 5).sum()),
        "median_descriptor_distance": float(np.median(distances)),
    }
    if selves is not None:
        row["found_itself"] = int(selves.sum())
    return row


def measure(ckpt: Path, work: Path, rec: dict, lap1: Path, poses_file: Path) -> dict:
    from transloc3d.data.lidar.formats import read_pcd
    from transloc3d.retrieval.recognizer import PlaceRecognizer

    files, poses, lap = rec["files"], rec["poses"], rec["lap"]
    in_db = np.flatnonzero(lap == 0)[::10]
    revisit = np.flatnonzero(lap == 1)[::5]
    scans = {i: read_pcd(files[i]) for i in np.concatenate([in_db, revisit])}
    out, indexes = {}, {}
    for frame, how in CASES:
        if frame not in indexes:
            indexes[frame] = _database(work, lap1, poses_file, frame, ckpt)
        r = PlaceRecognizer.load(indexes[frame], ckpt)
        first = poses[0][:3, 3]  # prepare-sequence puts the first scan at the origin
        rows = {}
        for name, queries in (("lap 1 (in the database)", in_db), ("lap 2 (revisits)", revisit)):
            errors, selves, dist = [], [], []
            for i in queries:
                pose = poses[i] if how == "pose" else np.eye(4)
                m = r.query(scans[i], k=1, name=files[i].name, pose=pose)[0]
                x, y = poses[i][:2, 3] - first[:2]
                errors.append(float(np.hypot(m.position[0] - y, m.position[1] - x)))
                selves.append(m.meta.timestamp == (int(files[i].stem) + 500) // 1000)  # ns -> us
                dist.append(m.distance)
            rows[name] = _stats(
                np.array(errors), np.array(selves) if name.startswith("lap 1") else None, dist
            )
            print(f"  {ckpt.parent.name} {frame}/{how} {name}: {rows[name]}")
        out[f"{frame}, {how}"] = {"database": len(r), **rows}
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", type=Path, required=True, metavar="CKPT")
    parser.add_argument("--work", type=Path, default=Path("out/frames"))
    parser.add_argument("--out", type=Path, default=RESULTS / "frames.json")
    args = parser.parse_args(argv)
    import torch

    cfg, rec, lap1 = _recording(args.work)
    poses_file = args.work / "recording" / "poses.tum"
    results = {}
    for ckpt in args.checkpoint:
        from transloc3d.models.checkpoint import read_checkpoint

        name = read_checkpoint(ckpt).model_config.name
        results[name] = {"checkpoint": str(ckpt), **measure(ckpt, args.work, rec, lap1, poses_file)}
    from dataclasses import asdict

    payload = {
        "benchmark": "frames",
        "environment": environment(torch.device("cpu")),
        "recording": {
            "config": asdict(cfg),
            "scans": len(rec["files"]),
            "laps": [int((rec["lap"] == k).sum()) for k in range(cfg.laps)],
        },
        "models": results,
    }
    write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
