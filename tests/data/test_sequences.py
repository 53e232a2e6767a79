"""Own-LiDAR loaders (KITTI, PCD, PLY, poses) and prepare-sequence on a tiny hand-made sequence."""

from __future__ import annotations

import numpy as np
import pytest

from transloc3d.data import sequences as S
from transloc3d.data.benchmark import load_benchmark, validate_bins
from transloc3d.data.preprocess import clean_points
from transloc3d.data.protocol import build_test_sets

PTS = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 7.0], [0.0, -1.0, 2.5]])


def test_pcd_ascii_and_binary(tmp_path):
    head = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
    head += "COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\n"
    rows = np.concatenate([PTS, np.ones((3, 1))], 1)
    (tmp_path / "a.pcd").write_text(
        head + "DATA ascii\n" + "\n".join(" ".join(map(str, r)) for r in rows)
    )
    assert np.allclose(S.read_pcd(tmp_path / "a.pcd"), PTS)
    (tmp_path / "b.pcd").write_bytes(
        (head + "DATA binary\n").encode() + rows.astype("<f4").tobytes()
    )
    assert np.allclose(S.read_pcd(tmp_path / "b.pcd"), PTS)
    (tmp_path / "c.pcd").write_bytes((head + "DATA binary\n").encode() + b"\0" * 20)
    with pytest.raises(ValueError, match="c.pcd: truncated PCD"):
        S.read_pcd(tmp_path / "c.pcd")
    (tmp_path / "d.pcd").write_bytes((head + "DATA binary_compressed\n").encode())
    with pytest.raises(ValueError, match="d.pcd: PCD DATA binary_compressed is not supported"):
        S.read_pcd(tmp_path / "d.pcd")


def test_ply_ascii_and_binary(tmp_path):
    head = "ply\nformat {}\nelement vertex 3\nproperty float x\nproperty float y\n"
    head += "property double z\nproperty uchar red\nelement face 0\n"
    head += "property list uchar int vertex_indices\nend_header\n"
    text = "\n".join(f"{a} {b} {c} 7" for a, b, c in PTS)
    (tmp_path / "a.ply").write_text(head.format("ascii 1.0") + text + "\n")
    assert np.allclose(S.read_ply(tmp_path / "a.ply"), PTS)
    rec = np.zeros(3, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f8"), ("r", "u1")])
    rec["x"], rec["y"], rec["z"] = PTS.T
    (tmp_path / "b.ply").write_bytes(head.format("binary_big_endian 1.0").encode() + rec.tobytes())
    assert np.allclose(S.read_ply(tmp_path / "b.ply"), PTS)


def test_poses_formats_and_errors(tmp_path):
    (tmp_path / "k.txt").write_text("1 0 0 5 0 1 0 6 0 0 1 7\n")
    m, t = S.read_poses(tmp_path / "k.txt")
    assert t is None and np.allclose(m[0][:3, 3], [5, 6, 7])
    # TUM: 90 degrees about z
    (tmp_path / "t.txt").write_text("0.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n")
    m, t = S.read_poses(tmp_path / "t.txt")
    assert t.tolist() == [0.5] and np.allclose(m[0][:3, :3] @ [1, 0, 0], [0, 1, 0])
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt: line 1: 3 values"):
        S.read_poses(tmp_path / "bad.txt")
    (tmp_path / "v.bin").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="v.bin: 20 bytes"):
        S.read_kitti_scan(tmp_path / "v.bin")


# Velodyne -> camera rotation as in KITTI: camera x right, y down, z forward.
TR = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1.0]])


def _write_kitti(root, n=31, step=1.0):
    """A vehicle moving 1 m per scan along x past a wall at y = 6 and poles, flat ground."""
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(-5, 45, (3000, 2)), np.zeros(3000)]
    wall = np.c_[rng.uniform(-5, 45, 3000), np.full(3000, 6.0), rng.uniform(0, 3, 3000)]
    poles = np.c_[
        np.repeat(np.arange(0, 40, 8.0), 60),
        np.full(300, -4.0),
        np.tile(np.linspace(0.5, 4, 60), 5),
    ]  # noqa: E501
    world = np.concatenate([ground, wall, poles]) - [0, 0, 1.73]  # sensor 1.73 m above ground
    (root / "velodyne").mkdir(parents=True)
    lines = []
    for k in range(n):
        velo_pose = np.eye(4)
        velo_pose[0, 3] = k * step
        cam_pose = TR @ velo_pose @ np.linalg.inv(TR)  # KITTI poses are camera poses
        lines.append(" ".join(f"{v:.9f}" for v in cam_pose[:3].ravel()))
        local = world - velo_pose[:3, 3]
        scan = np.c_[local, np.zeros(len(local))].astype("<f4")
        (root / "velodyne" / f"{k:06d}.bin").write_bytes(scan.tobytes())
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "calib.txt").write_text(
        "P0: 0 0 0 0 0 0 0 0 0 0 0 0\nTr: " + " ".join(f"{v:.9f}" for v in TR[:3].ravel()) + "\n"
    )
    (root / "times.txt").write_text("\n".join(f"{0.1 * k:.6f}" for k in range(n)) + "\n")


def test_kitti_sequence_to_submaps(tmp_path, cli_main):
    seq = tmp_path / "seq"
    _write_kitti(seq)
    files, mats, stamps, reader = S.load_sequence(
        "kitti", seq / "velodyne", seq / "poses.txt", seq / "calib.txt", seq / "times.txt"
    )
    assert np.allclose(mats[:, :3, 3], np.c_[np.arange(31.0), np.zeros((31, 2))], atol=1e-6)
    assert stamps[:3].tolist() == [0, 100000, 200000]
    cfg = S.SequenceConfig(window=20.0, spacing=5.0, crop=15.0)
    windows = S.sequence_windows(mats, cfg)
    assert [c for c, _ in windows] == [10, 15, 20]  # centres every 5 m, 10 m from either end
    assert windows[0][1] == list(range(0, 20))
    pts = S.window_points(files, mats, reader, windows[0][1], {})
    pts = clean_points(pts, cfg.preprocess(), centre=mats[windows[0][0]][:2, 3])
    assert (pts[:, 2] > -1.73 + 0.3).all()  # the ground is gone, the wall and poles are kept
    assert np.isclose(pts[:, 1], 6.0).sum() > 1000 and np.isclose(pts[:, 1], -4.0).sum() > 100
    assert (np.abs(pts[:, 0] - 10.0) <= 15.0).all()

    out = tmp_path / "bench"
    argv = [
        "prepare-sequence",
        "--format",
        "kitti",
        "--scans",
        str(seq / "velodyne"),
        "--poses",
        str(seq / "poses.txt"),
        "--calib",
        str(seq / "calib.txt"),
        "--times",
        str(seq / "times.txt"),
        "--out",
        str(out),
        "--run",
        "seq00",
        "--spacing",
        "5",
        "--crop",
        "15",
    ]
    assert cli_main(argv) == 0
    assert cli_main(argv[:-5] + ["seq01", "--spacing", "5", "--crop", "15"]) == 0
    bench = load_benchmark(out, "sequences")
    assert validate_bins(bench) == 6 * 2  # 3 submaps per run, each folder listed twice
    sub = bench.run("seq00").test
    assert sub.timestamps == ("1000000", "1500000", "2000000")
    assert np.allclose(sub.positions, [[0, 10], [0, 15], [0, 20]], atol=1e-6)  # northing, easting
    sets = build_test_sets(out, "sequences", use_cache=False)
    assert sets.run_names == ["seq00", "seq01"]
    # the same trajectory twice: each query's neighbours within 25 m in the other run
    assert [x.tolist() for x in sets.neighbours[(0, 1)]] == [[0, 1, 2]] * 3
    assert cli_main(argv[:-4] + ["--spacing", "7"]) == 2  # another layout in the same dataset
