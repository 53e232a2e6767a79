"""prepare-sequence on tiny hand-made sequences: every scan at its own pose (numeric and timestamp
names, KITTI with its calibration), each scan written once, and `prepare` accepting the output.

Each scan holds flat ground 1.7 m below the sensor and exactly 4096 points of its own above it, so
that a submap made from one scan is, with no resampling, those points in the world frame shifted
to zero mean and scaled into [-1, 1]: the oracle below computes that from the generator, not from
the files.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from tests.recordings import KITTI_TR
from transloc3d.data.benchmark.files import load_benchmark, read_bin, validate_bins
from transloc3d.data.benchmark.protocol import build_test_sets
from transloc3d.data.lidar import sequences as S
from transloc3d.data.lidar.formats import read_pcd
from transloc3d.data.lidar.preprocess import SubmapPreprocess, clean_points, preprocess_points
from transloc3d.data.lidar.sequence_file import SEQUENCE_FILE, SequenceConfig, read_sequence_info

_G = np.arange(-12, 12.01, 0.5)
GROUND = np.c_[np.repeat(_G, len(_G)), np.tile(_G, len(_G)), np.full(len(_G) ** 2, -1.7)]


def _objects(k: int) -> np.ndarray:
    """Scan k's own 4096 points above the ground (sensor frame), already float32-exact."""
    rng = np.random.default_rng(1000 + k)
    pts = np.c_[rng.uniform(-8, 8, (4096, 2)), rng.uniform(-1.2, 1.3, 4096)]
    return pts.astype(np.float32).astype(np.float64)


def _scan(k: int) -> np.ndarray:
    return np.concatenate([GROUND, _objects(k)])


def _pose(x, y, yaw_deg=0.0):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = x, y
    return m


def _expected_submap(k: int, pose: np.ndarray, frame: str = "world") -> np.ndarray:
    """Scan k's own points in the world (``world``) or as the sensor saw them (``sensor``),
    zero mean, scaled into [-1, 1]."""
    pts = _objects(k) @ pose[:3, :3].T + pose[:3, 3] if frame == "world" else _objects(k)
    centred = pts - pts.mean(0)
    return centred / np.abs(centred).max()


def _write_pcd(path, pts, encoding="binary"):
    PointCloud.from_xyz_points(pts.astype(np.float32)).save(path, encoding=Encoding(encoding))


def _pcd_scans(folder, count):
    """``folder`` made and filled with the scans ``0.pcd`` .. ``{count - 1}.pcd`` (``_scan(k)``)."""
    folder.mkdir()
    for k in range(count):
        _write_pcd(folder / f"{k}.pcd", _scan(k))
    return folder


def _pose_line(m):
    return " ".join(f"{v:.12g}" for v in m[:3].ravel())


def _prepared(out, run, dataset="sequences"):
    """(timestamps, positions, submaps) of a prepared run, read back through load_benchmark."""
    bench = load_benchmark(out, dataset)
    sub = bench.run(run).test
    folder = out / sub.folder
    return sub.timestamps, sub.positions, [read_bin(folder / f"{t}.bin") for t in sub.timestamps]


def _prepare_accepts(cli_main, out):
    assert cli_main(["prepare", "--root", str(out), "--no-pickles"]) == 0


def _argv(fmt, scans, poses, out, run, *extra):
    base = ["prepare-sequence", "--format", fmt, "--scans", str(scans), "--out", str(out)]
    return base + (["--poses", str(poses)] if poses else []) + ["--run", run, *extra]


def test_unpadded_names_each_scan_at_its_own_pose(tmp_path, cli_main):
    """0.pcd .. 11.pcd with a pose per line: 10.pcd is the 11th scan, not the 3rd."""
    seq = _pcd_scans(tmp_path / "seq", 12)
    poses = [_pose(10.0 * k, 0.5 * k * k, 5.0 * k) for k in range(12)]
    (tmp_path / "poses.txt").write_text("\n".join(_pose_line(m) for m in poses) + "\n")
    out = tmp_path / "bench"
    argv = _argv("pcd", seq, tmp_path / "poses.txt", out, "r0", "--single-scan", "--spacing", "1")
    assert cli_main(argv) == 0
    stamps, positions, clouds = _prepared(out, "r0")
    assert stamps == tuple(str(100000 * k) for k in range(12))  # 10 Hz: no times given
    expected_ne = [(m[1, 3], m[0, 3]) for m in poses]  # northing = y, easting = x
    assert np.allclose(positions, expected_ne, atol=1e-9)
    for k in range(12):
        # The default frame is the sensor's: each submap is its scan as the LiDAR saw it, and
        # exactly what the recogniser makes of that raw scan.
        assert np.allclose(clouds[k], _expected_submap(k, poses[k], "sensor"), atol=1e-9), k
        raw = preprocess_points(read_pcd(seq / f"{k}.pcd"), SubmapPreprocess())
        assert np.array_equal(clouds[k], raw), k
    info = json.loads((out / "sequences" / SEQUENCE_FILE).read_text())
    assert info["config"]["preprocess"] == SubmapPreprocess().to_dict()
    assert info["runs"]["r0"]["pairing"] == "order" and info["runs"]["r0"]["scans_used"] == 12
    _prepare_accepts(cli_main, out)
    # The world frame: each scan turned by its pose's rotation.
    assert cli_main([*argv, "--dataset", "w", "--frame", "world"]) == 0
    _, _, clouds = _prepared(out, "r0", "w")
    for k in range(12):
        assert np.allclose(clouds[k], _expected_submap(k, poses[k]), atol=1e-9), k
    assert read_sequence_info(out / "w").config.frame == "world"


def _ns_text(ns: int) -> str:
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def test_timestamp_names_matched_to_tum_poses_by_time(tmp_path, cli_main, capsys):
    """binary_compressed scans named by their time, TUM poses at 20 Hz from a clock offset by
    13 ms: each scan gets the pose interpolated at its own time; the scans before the first and
    after the last pose are dropped, with a note."""
    t0 = 1571647000 * 10**9
    v, yaw = 30.0, 30.0  # m/s along the heading, degrees
    heading = np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))])

    def pose_at(ns):
        return _pose(*(v * (ns - t0) / 1e9 * heading), yaw)

    scan_ns = (
        [t0 - 5 * 10**8] + [t0 + k * 10**8 + 13 * 10**6 for k in range(1, 11)] + [t0 + 3 * 10**9]
    )
    seq = tmp_path / "seq"
    seq.mkdir()
    for k, ns in enumerate(scan_ns):
        _write_pcd(seq / f"{_ns_text(ns)}.pcd", _scan(k), "binary_compressed")
    assert b"DATA binary_compressed" in (seq / f"{_ns_text(scan_ns[1])}.pcd").read_bytes()[:300]
    q = f"0 0 {np.sin(np.radians(yaw / 2)):.17g} {np.cos(np.radians(yaw / 2)):.17g}"
    lines = []
    for j in range(31):
        ns = t0 + j * 5 * 10**7
        x, y = v * (ns - t0) / 1e9 * heading
        lines.append(f"{_ns_text(ns)} {x:.17g} {y:.17g} 0 {q}")
    rng = np.random.default_rng(0)
    (tmp_path / "tum.txt").write_text("\n".join(lines[i] for i in rng.permutation(31)) + "\n")
    out = tmp_path / "bench"
    argv = _argv("pcd", seq, tmp_path / "tum.txt", out, "r0", "--single-scan", "--spacing", "1.5")
    assert cli_main([*argv, "--frame", "world"]) == 0
    assert "dropped 1 scans before the first pose and 1 after the last" in capsys.readouterr().out
    stamps, positions, clouds = _prepared(out, "r0")
    assert stamps == tuple(str(ns // 1000) for ns in scan_ns[1:11])  # integer microseconds
    first = pose_at(scan_ns[1])[:2, 3]
    expected = [pose_at(ns)[:2, 3] - first for ns in scan_ns[1:11]]
    assert np.allclose(positions, [(y, x) for x, y in expected], atol=1e-6)
    for k in range(1, 11):
        assert np.allclose(clouds[k - 1], _expected_submap(k, pose_at(scan_ns[k])), atol=1e-9)
    _prepare_accepts(cli_main, out)
    # Index names cannot be matched to TUM times, and the counts differ: refused.
    idx = _pcd_scans(tmp_path / "idx", 3)
    assert cli_main(_argv("pcd", idx, tmp_path / "tum.txt", tmp_path / "other", "r1")) == 2
    assert "31 poses for 3 scans" in capsys.readouterr().err


def test_gap_in_the_poses_is_refused(tmp_path):
    seq = tmp_path / "seq"
    seq.mkdir()
    for k in range(4):
        _write_pcd(seq / f"{k}.5.pcd", _scan(k))  # at 0.5, 1.5, 2.5, 3.5 s
    q = "0 0 0 1"
    (tmp_path / "tum.txt").write_text(f"0.5 0 0 0 {q}\n1.5 10 0 0 {q}\n3.5 30 0 0 {q}\n")
    with pytest.raises(ValueError, match=r"1 scans between posed ones have no pose within 0.1 s"):
        S.load_sequence("pcd", seq, tmp_path / "tum.txt")
    seq = S.load_sequence("pcd", seq, tmp_path / "tum.txt", pose_tolerance=1.0)
    assert np.allclose(seq.mats[:, 0, 3], [0, 10, 20, 30])  # interpolated across the gap


TR = KITTI_TR  # velodyne -> camera: camera x right, y down, z forward


def _write_kitti_scans(root, velo_poses, scans):
    (root / "velodyne").mkdir(parents=True)
    for k, pts in enumerate(scans):
        rows = np.c_[pts, np.zeros(len(pts))].astype("<f4")
        (root / "velodyne" / f"{k:06d}.bin").write_bytes(rows.tobytes())
    cam = [TR @ m @ np.linalg.inv(TR) for m in velo_poses]  # KITTI poses are camera poses
    (root / "poses.txt").write_text("\n".join(_pose_line(m) for m in cam) + "\n")
    (root / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + _pose_line(TR) + "\n"
    )


def test_kitti_needs_calib_and_then_travels_in_the_ground_plane(tmp_path, cli_main, capsys):
    """Three scans 4 m and 12 m apart with a 90 degree turn: without the calibration the
    distance would be read in the camera's x-y plane (forward is its z) and make one submap."""
    velo = [_pose(0, 0), _pose(4, 0, 90), _pose(4, 12, 90)]
    seq = tmp_path / "seq"
    _write_kitti_scans(seq, velo, [_scan(k) for k in range(3)])
    out = tmp_path / "bench"
    argv = _argv("kitti", seq / "velodyne", seq / "poses.txt", out, "k0", "--single-scan")
    assert cli_main(argv + ["--spacing", "2"]) == 2
    err = capsys.readouterr().err
    assert "KITTI poses are camera poses" in err and "--calib <sequence>/calib.txt" in err
    assert not (out / "sequences" / "k0").exists()
    calib = ["--calib", str(seq / "calib.txt"), "--frame", "world"]
    assert cli_main(argv + ["--spacing", "2", *calib]) == 0
    stamps, positions, clouds = _prepared(out, "k0")
    assert np.allclose(positions, [[0, 0], [0, 4], [12, 4]], atol=1e-6)  # (northing, easting)
    for k in range(3):
        assert np.allclose(clouds[k], _expected_submap(k, velo[k]), atol=1e-6)
    _prepare_accepts(cli_main, out)
    # 12 values a line given as LiDAR poses of .pcd scans, but really camera poses: refused.
    pcd = _pcd_scans(tmp_path / "pcd", 3)
    assert cli_main(_argv("pcd", pcd, seq / "poses.txt", tmp_path / "other", "p0")) == 2
    assert "a plane tilted 90 degrees from the x-y plane" in capsys.readouterr().err
    # Straight ahead, the camera poses have no plane, but climb 8 m along z and none in x-y.
    cam = [TR @ _pose(4.0 * k, 0) @ np.linalg.inv(TR) for k in range(3)]
    (seq / "straight.txt").write_text("\n".join(_pose_line(m) for m in cam) + "\n")
    assert cli_main(_argv("pcd", pcd, seq / "straight.txt", tmp_path / "o2", "p0")) == 2
    assert "move 8.0 m along z but only 0.0 m in x-y" in capsys.readouterr().err


def test_kitti_windows(tmp_path, cli_main):
    """A vehicle moving 1 m per scan along x past a wall at y = 6 and poles: 20 m windows every
    5 m, cropped, ground removed, each exactly what preprocess_points makes of the window."""
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(-5, 45, (3000, 2)), np.zeros(3000)]
    wall = np.c_[rng.uniform(-5, 45, 3000), np.full(3000, 6.0), rng.uniform(0, 3, 3000)]
    poles = np.c_[
        np.repeat(np.arange(0, 40, 8.0), 60),
        np.full(300, -4.0),
        np.tile(np.linspace(0.5, 4, 60), 5),
    ]
    world = np.concatenate([ground, wall, poles]) - [0, 0, 1.73]  # sensor 1.73 m above ground
    velo = [_pose(k, 0) for k in range(31)]
    seq = tmp_path / "seq"
    _write_kitti_scans(seq, velo, [world - [k, 0, 0] for k in range(31)])
    (seq / "times.txt").write_text("\n".join(f"{0.1 * k:.6e}" for k in range(31)) + "\n")
    cfg = SequenceConfig(window=20.0, spacing=5.0, crop=15.0)
    loaded = S.load_sequence(
        "kitti", seq / "velodyne", seq / "poses.txt", seq / "calib.txt", seq / "times.txt"
    )
    assert np.allclose(loaded.mats[:, :3, 3], np.c_[np.arange(31.0), np.zeros((31, 2))], atol=1e-6)
    assert loaded.stamps_us[:3].tolist() == [0, 100000, 200000]
    windows = S.sequence_windows(loaded.mats, cfg)
    assert [c for c, _ in windows] == [10, 15, 20]  # centres every 5 m, 10 m from either end
    assert windows[0][1] == list(range(0, 20))
    # The window in the frame of its central scan (sensor at x = 10): the world shifted by -10.
    pts = S.window_points(loaded, 10, windows[0][1], cfg.frame, {})
    kept = clean_points(pts, cfg.preprocess())
    assert (kept[:, 2] > -1.73 + 0.3).all()  # the ground is gone, the wall and poles are kept
    assert np.isclose(kept[:, 1], 6.0, atol=1e-5).sum() > 1000
    assert np.isclose(kept[:, 1], -4.0, atol=1e-5).sum() > 100
    assert (np.abs(kept[:, 0]) <= 15.0).all()
    assert np.isclose(kept[:, 0] % 8.0, 6.0, atol=1e-4).sum() > 100  # poles at x = 0, 8, ... - 10

    out = tmp_path / "bench"
    argv = _argv(
        "kitti", seq / "velodyne", seq / "poses.txt", out, "seq00",
        "--calib", str(seq / "calib.txt"), "--times", str(seq / "times.txt"),
        "--spacing", "5", "--crop", "15",
    )  # fmt: skip
    assert cli_main(argv) == 0
    assert cli_main([a if a != "seq00" else "seq01" for a in argv]) == 0
    bench = load_benchmark(out, "sequences")
    assert validate_bins(bench) == 6 * 2  # 3 submaps per run, each folder listed twice
    stamps, positions, clouds = _prepared(out, "seq00")
    assert stamps == ("1000000", "1500000", "2000000")
    assert np.allclose(positions, [[0, 10], [0, 15], [0, 20]], atol=1e-6)  # northing, easting
    # The first window's submap is preprocess_points of its points with a fresh generator.
    assert np.array_equal(clouds[0], preprocess_points(pts, cfg.preprocess()))
    sets = build_test_sets(out, "sequences", use_cache=False)
    assert sets.run_names == ["seq00", "seq01"]
    # the same trajectory twice: each query's neighbours within 25 m in the other run
    assert [x.tolist() for x in sets.neighbours[(0, 1)]] == [[0, 1, 2]] * 3
    _prepare_accepts(cli_main, out)
    assert cli_main(argv[:-4] + ["--spacing", "7"]) == 2  # another layout in the same dataset
    assert cli_main(argv[:-2] + ["--crop", "14"]) == 2  # other preprocessing, same layout


def test_other_preprocessing_in_the_same_dataset_is_refused(tmp_path, cli_main, capsys):
    seq = _pcd_scans(tmp_path / "seq", 3)
    poses = [_pose(10.0 * k, 0) for k in range(3)]
    (tmp_path / "poses.txt").write_text("\n".join(_pose_line(m) for m in poses) + "\n")
    out = tmp_path / "bench"
    argv = _argv("pcd", seq, tmp_path / "poses.txt", out, "a", "--single-scan")
    assert cli_main(argv) == 0
    assert cli_main([*argv[:-2], "b", "--single-scan", "--ground", "0.4"]) == 2
    err = capsys.readouterr().err
    assert "sequence.json: its runs were prepared with other settings" in err
    assert "'preprocess'" in err and not (out / "sequences" / "b").exists()
    info = read_sequence_info(out / "sequences")
    assert info.config.preprocess() == SubmapPreprocess()


@pytest.mark.parametrize(
    ("mode", "spacing"), [("--single-scan", "0.5"), ("--single-scan", "25"), ("windows", "0.5")]
)
def test_each_scan_written_once_at_any_spacing(tmp_path, cli_main, mode, spacing):
    """Scans 10 m apart: a finer spacing than the scans must not write a scan twice (the CSV
    would repeat timestamps, which prepare refuses)."""
    seq = _pcd_scans(tmp_path / "seq", 6)
    poses = [_pose(10.0 * k, 0) for k in range(6)]
    (tmp_path / "poses.txt").write_text("\n".join(_pose_line(m) for m in poses) + "\n")
    out = tmp_path / "bench"
    extra = ["--single-scan"] if mode == "--single-scan" else ["--window", "20"]
    argv = _argv("pcd", seq, tmp_path / "poses.txt", out, "r", *extra, "--spacing", spacing)
    assert cli_main(argv) == 0
    stamps, positions, _ = _prepared(out, "r")
    expected = {
        ("--single-scan", "0.5"): [0, 10, 20, 30, 40, 50],  # every scan, once
        ("--single-scan", "25"): [0, 30],  # the first scan at least 25 m on
        ("windows", "0.5"): [10, 20, 30, 40],  # centres 10 m from either end
    }[(mode, spacing)]
    assert np.allclose(positions[:, 1], expected) and len(set(stamps)) == len(stamps)
    _prepare_accepts(cli_main, out)


def test_ply_sequence(tmp_path, cli_main):
    seq = tmp_path / "seq"
    seq.mkdir()
    for k in range(3):
        pts = _scan(k).astype("<f4")
        head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        head += "property float x\nproperty float y\nproperty float z\nend_header\n"
        (seq / f"scan_{k:03d}.ply").write_bytes(head.encode() + pts.tobytes())
    poses = [_pose(0, 10.0 * k, 90) for k in range(3)]
    (tmp_path / "poses.txt").write_text(
        "\n".join(" ".join(f"{v:.12g}" for v in m.ravel()) for m in poses) + "\n"
    )
    out = tmp_path / "bench"
    argv = _argv("ply", seq, tmp_path / "poses.txt", out, "r", "--single-scan", "--frame", "world")
    assert cli_main(argv) == 0
    _, positions, clouds = _prepared(out, "r")
    assert np.allclose(positions, [[0, 0], [10, 0], [20, 0]], atol=1e-9)
    for k in range(3):
        assert np.allclose(clouds[k], _expected_submap(k, poses[k]), atol=1e-9)
    _prepare_accepts(cli_main, out)


def test_bad_sequences_are_refused(tmp_path):
    seq = tmp_path / "seq"
    seq.mkdir()
    for name in ("0.pcd", "1.pcd"):
        _write_pcd(seq / name, _scan(0))
    (tmp_path / "one.txt").write_text(_pose_line(_pose(0, 0)) + "\n")
    with pytest.raises(ValueError, match="1 poses for 2 scans"):
        S.load_sequence("pcd", seq, tmp_path / "one.txt")
    with pytest.raises(ValueError, match="--calib is for --format kitti"):
        S.load_sequence("pcd", seq, tmp_path / "one.txt", calib=tmp_path / "one.txt")
    with pytest.raises(ValueError, match="--format pcd needs --poses"):
        S.load_sequence("pcd", seq)
    with pytest.raises(ValueError, match="unknown sequence format 'las'"):
        S.load_sequence("las", seq, tmp_path / "one.txt")
    (tmp_path / "t.txt").write_text("0.5\n0.5\n")
    (tmp_path / "two.txt").write_text((_pose_line(_pose(0, 0)) + "\n") * 2)
    with pytest.raises(ValueError, match="1.pcd is not later than 0.pcd"):
        S.load_sequence("pcd", seq, tmp_path / "two.txt", times=tmp_path / "t.txt")
    with pytest.raises(ValueError, match=r"spacing \(0\) between windows must be positive"):
        SequenceConfig(spacing=0)
    with pytest.raises(ValueError, match=r"window \(0\) must be a positive"):
        SequenceConfig(window=0)
    assert SequenceConfig(single_scan=True).spacing == 0  # every scan
    assert SequenceConfig().spacing == 10


def test_help_shows_the_defaults(cli_main, capsys):
    with pytest.raises(SystemExit):
        cli_main(["prepare-sequence", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for shown in (
        "half-size of the horizontal box, m (default: 25.0)",
        "(default: sensor)",
        "(default: 512)",
        "0, every scan, with --single-scan",
        "(default: 0.1)",
    ):
        assert shown in text, shown
    assert "(default: None)" not in text and "(default: False)" not in text
