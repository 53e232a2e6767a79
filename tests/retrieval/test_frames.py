"""A raw scan that is in the database, queried as a robot sends it, finds itself at distance 0:
for every frame convention and every input format, through prepare-sequence, index build and
index query, and through PlaceRecognizer.

The scans face five different headings, so that a database turned to the world's axes and a
query left in the sensor's frame (or the reverse) cannot agree.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.eval.helpers import make_checkpoint
from tests.recordings import FORMATS, pose, write_recording
from transloc3d.data.lidar.formats import read_pcd
from transloc3d.retrieval.index import PlaceIndex
from transloc3d.retrieval.recognizer import CloudError, PlaceRecognizer

T0 = 1_700_000_000 * 10**9
YAWS = (0.0, 72.0, 144.0, 216.0, 288.0)
POSES = [pose(7.0 * k, 3.0 * (k % 2), yaw) for k, yaw in enumerate(YAWS)]
TIMES = [T0 + k * 10**9 for k in range(len(POSES))]
_G = np.arange(-12, 12.01, 0.5)
GROUND = np.c_[np.repeat(_G, len(_G)), np.tile(_G, len(_G)), np.full(len(_G) ** 2, -1.7)]


def _scan(k: int) -> np.ndarray:
    """Flat ground and 3000 points of scan k's own, in a box longer than wide (so that a turn
    shows), already float32-exact."""
    rng = np.random.default_rng(500 + k)
    objects = np.c_[
        rng.uniform(-10, 10, 3000), rng.uniform(-5, 5, 3000), rng.uniform(-1.2, 2, 3000)
    ]
    return np.concatenate([GROUND, objects]).astype(np.float32).astype(np.float64)


SCANS = [_scan(k) for k in range(len(POSES))]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "m.pt", 0)


def _frame_args(frame: str) -> list[str]:
    return [] if frame == "sensor" else ["--frame", frame]  # sensor is the default


def _database(tmp_path, cli_main, fmt: str, frame: str, ckpt):
    """The recording in ``fmt``, prepared one submap per scan in ``frame`` and indexed."""
    rec = write_recording(tmp_path / "rec", fmt, SCANS, POSES, TIMES)
    out = tmp_path / "prepared"
    argv = ["prepare-sequence", *rec.prepare_args(), "--out", str(out), "--run", "r0"]
    assert cli_main([*argv, "--single-scan", *_frame_args(frame)]) == 0
    index = tmp_path / "map.npz"
    build = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(out / "sequences")]
    assert cli_main([*build, "--out", str(index), "--quiet"]) == 0
    return rec, index


@pytest.mark.parametrize("frame", ["sensor", "world"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_a_raw_scan_in_the_database_finds_itself(tmp_path, cli_main, capsys, ckpt, fmt, frame):
    rec, index = _database(tmp_path, cli_main, fmt, frame, ckpt)
    capsys.readouterr()
    q = ["index", "query", "--index", str(index), "--checkpoint", str(ckpt), str(rec.scans)]
    if fmt == "rosbag":
        q += ["--topic", "/points"]
    if frame == "world":  # the robot sends each scan with its pose
        q += [a for a in rec.pose_args if a != "/points" and a != "--topic"]
    assert cli_main([*q, "-k", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["queries"]) == len(SCANS)
    for k, query in enumerate(doc["queries"]):
        top = query["matches"][0]
        assert top["entry"] == k, (k, query["file"])  # entries are the scans in time order
        assert top["distance"] <= 1e-4, (k, top["distance"])
        assert query["matches"][1]["distance"] > 1e-2  # the others are not equal to it
    assert doc["frame"] == frame and PlaceIndex.load(index).preprocess.frame == frame


def test_the_recogniser_in_python_needs_the_pose_of_a_world_database(tmp_path, cli_main, ckpt):
    rec, index = _database(tmp_path, cli_main, "pcd", "world", ckpt)
    r = PlaceRecognizer.load(index, ckpt)
    scan = read_pcd(rec.files[2])
    with pytest.raises(CloudError, match=r"query: the database is in the world frame .* pose"):
        r.query(scan)
    best = r.query(scan, k=1, pose=POSES[2])[0]
    assert best.meta.timestamp == TIMES[2] // 1000 and best.distance <= 1e-4
    # A pose's 3 x 3 part must be a rotation.
    with pytest.raises(CloudError, match="is not a rotation"):
        r.query(scan, pose=2 * POSES[2])


def test_the_recogniser_in_python_takes_raw_scans_of_a_sensor_database(tmp_path, cli_main, ckpt):
    rec, index = _database(tmp_path, cli_main, "pcd", "sensor", ckpt)
    r = PlaceRecognizer.load(index, ckpt)
    for k, f in enumerate(rec.files):
        best = r.query(read_pcd(f), k=1, pose=POSES[k])[0]  # a pose is not needed, nor used
        assert best.meta.timestamp == TIMES[k] // 1000 and best.distance <= 1e-4


def test_a_sequence_prepared_before_frames_were_recorded_is_a_world_one(tmp_path, cli_main, ckpt):
    """Its submaps were made in the world's axes: raw queries without a pose are refused."""
    rec = write_recording(tmp_path / "rec", "pcd", SCANS, POSES, TIMES)
    out = tmp_path / "prepared"
    argv = ["prepare-sequence", *rec.prepare_args(), "--out", str(out), "--run", "r0"]
    assert cli_main([*argv, "--single-scan", "--frame", "world"]) == 0
    info = out / "sequences" / "sequence.json"
    doc = json.loads(info.read_text())
    del doc["config"]["preprocess"]["frame"], doc["config"]["preprocess"]["min_points"]
    info.write_text(json.dumps(doc))
    index = tmp_path / "map.npz"
    build = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(out / "sequences")]
    assert cli_main([*build, "--out", str(index), "--quiet"]) == 0
    assert PlaceIndex.load(index).preprocess.frame == "world"
    q = ["index", "query", "--index", str(index), "--checkpoint", str(ckpt), str(rec.files[1])]
    assert cli_main(q) == 2
    # Another run with the default (sensor) frame cannot join that dataset.
    assert cli_main([*argv[:-1], "r1", "--single-scan"]) == 2
