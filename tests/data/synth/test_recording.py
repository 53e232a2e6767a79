"""The synthetic recording: raw scans in their sensor frame at the poses of the TUM file, read
back by prepare-sequence as a robot's recording is."""

from __future__ import annotations

import json

import numpy as np

from transloc3d.data.lidar.formats import read_pcd
from transloc3d.data.lidar.poses import order_scans, read_poses
from transloc3d.data.synth.recording import RECORDING_FILE, RecordingConfig, write_recording


def test_scans_lie_in_the_world_at_their_poses(tmp_path, cli_main, capsys):
    cfg = RecordingConfig(preset="mini", laps=2, scan_spacing=25.0)
    rec = write_recording(cfg, tmp_path / "rec")
    names = order_scans(list(rec.scans.glob("*.pcd")), rec.scans)
    assert names.kind == "timestamp" and names.times_ns.tolist() == rec.times_ns.tolist()
    doc = json.loads((rec.path / RECORDING_FILE).read_text())
    assert sum(doc["laps"]) == len(rec.files) and len(doc["laps"]) == 2
    assert (np.bincount(rec.lap) == doc["laps"]).all()
    pf = read_poses(rec.poses_file)  # TUM, times in ns
    assert pf.times_ns.tolist() == rec.times_ns.tolist()
    np.testing.assert_allclose(pf.mats, rec.poses, atol=1e-8)
    for f, m in zip(rec.files, rec.poses, strict=True):
        world = read_pcd(f) @ m[:3, :3].T + m[:3, 3]
        # Moved by its pose, a scan stands on the city's ground (z = 0) and in no building:
        # its lowest returns are the ground, seen about 1.8 m below the sensor.
        assert abs(np.quantile(world[:, 2], 0.02)) < 0.1
        assert np.isclose(m[2, 3], cfg.sensor.height) and np.isclose(m[2, 2], 1.0)
    # Laps are revisits: lap 2 starts where lap 1 did, a minute and a route later.
    first = np.flatnonzero(rec.lap == 1)[0]
    assert np.linalg.norm(rec.poses[first][:2, 3] - rec.poses[0][:2, 3]) < 5.0
    out = tmp_path / "prepared"
    argv = ["prepare-sequence", "--format", "pcd", "--scans", str(rec.scans), "--poses"]
    argv += [str(rec.poses_file), "--out", str(out), "--run", "r", "--single-scan"]
    assert cli_main(argv) == 0
    assert f"wrote {len(rec.files)} submaps from {len(rec.files)} scans" in capsys.readouterr().out
