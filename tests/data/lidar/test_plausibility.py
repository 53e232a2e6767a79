"""Plausible mistakes in a user's recording, each refused or noted with the figure that looks
wrong, where they used to write submaps without a word: times in ms/us/ns, empty and all-NaN
scans, poses in millimetres, quaternions written w x y z, a column-major pose file, a scan
with a handful of points, and a KITTI folder with gaps."""

from __future__ import annotations

import numpy as np
import pytest

from tests.recordings import KITTI_TR, pose, quaternion_xyzw, tum_lines, write_pcd
from transloc3d.data.benchmark.files import load_benchmark, read_bin
from transloc3d.data.lidar import formats as F
from transloc3d.data.lidar import poses as P
from transloc3d.data.lidar.sequence_file import read_sequence_info

T0 = 1_700_000_000 * 10**9
_G = np.arange(-12, 12.01, 0.5)
GROUND = np.c_[np.repeat(_G, len(_G)), np.tile(_G, len(_G)), np.full(len(_G) ** 2, -1.7)]


def _scan(k: int) -> np.ndarray:
    rng = np.random.default_rng(900 + k)
    objects = np.c_[rng.uniform(-8, 8, (4096, 2)), rng.uniform(-1.2, 1.5, 4096)]
    return np.concatenate([GROUND, objects]).astype(np.float32).astype(np.float64)


def _walk(n: int = 10, step: float = 1.5):
    """A walk at 1.5 m/s, a scan a second, turning 20 degrees a scan."""
    return [pose(step * k, 0.2 * k, 20.0 * k) for k in range(n)], [T0 + k * 10**9 for k in range(n)]


def _pcd_folder(tmp_path, scans, times) -> object:
    folder = tmp_path / "scans"
    folder.mkdir()
    for ns, pts in zip(times, scans, strict=True):
        write_pcd(folder / f"{ns}.pcd", pts)
    return folder


def _argv(scans, poses, out, *extra):
    base = ["prepare-sequence", "--format", "pcd", "--scans", str(scans), "--poses", str(poses)]
    return [*base, "--out", str(out), "--run", "r0", "--single-scan", *extra]


# --- 2. times and empty scans -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "ns"),
    [
        ("1700000000.25", T0 + 25 * 10**7),  # seconds
        ("1700000000250", T0 + 25 * 10**7),  # ms
        ("1700000000250000", T0 + 25 * 10**7),  # us
        ("1700000000250000000", T0 + 25 * 10**7),  # ns
        ("12", 12 * 10**9),  # seconds from the start
        ("1.5e-1", 15 * 10**7),
    ],
)
def test_tum_times_in_any_unit(tmp_path, text, ns):
    (tmp_path / "t.txt").write_text(f"{text} 1 2 3 0 0 0 1\n")
    assert P.read_poses(tmp_path / "t.txt").times_ns.tolist() == [ns]
    (tmp_path / "times.txt").write_text(f"{text}\n")
    assert P.read_times(tmp_path / "times.txt").tolist() == [ns]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("17000000002", "an integer time of 11 digits is neither seconds"),
        ("1700000000250000000000", "an integer time of 22 digits"),
        ("1e12", "beyond the year 2262"),
        ("-5", "negative"),
        ("noon", "'noon' is not a time"),
    ],
)
def test_times_that_cannot_be_read_are_refused_naming_the_line(tmp_path, text, message):
    (tmp_path / "t.txt").write_text(f"# header\n0 0 0 0 0 0 0 1\n{text} 1 2 3 0 0 0 1\n")
    with pytest.raises(ValueError, match=rf"t.txt: line 3: .*{message}"):
        P.read_poses(tmp_path / "t.txt")


def test_empty_and_all_nan_scans_are_named(tmp_path, cli_main, capsys):
    poses, times = _walk(6)
    scans = [_scan(k) for k in range(6)]
    folder = _pcd_folder(tmp_path, scans, times)
    write_pcd(folder / f"{times[2]}.pcd", np.full((100, 3), np.nan))
    write_pcd(folder / f"{times[4]}.pcd", np.zeros((0, 3)))
    (tmp_path / "p.tum").write_text(tum_lines(times, poses))
    assert cli_main(_argv(folder, tmp_path / "p.tum", tmp_path / "out")) == 0
    out = capsys.readouterr().out
    assert "wrote 4 submaps from 6 scans" in out
    assert "2 scans without returns, left out" in out
    assert f"{times[2]}.pcd: all 100 points are NaN or infinite" in out
    assert f"{times[4]}.pcd: the cloud has no points" in out
    with pytest.raises(ValueError, match=rf"{times[2]}.pcd: all 100 points are NaN or infinite"):
        F.read_pcd(folder / f"{times[2]}.pcd")


# --- 3. poses that cannot be metres of a z-up world ---------------------------------------------


def test_poses_in_millimetres_are_refused(tmp_path, cli_main, capsys):
    poses, times = _walk()
    folder = _pcd_folder(tmp_path, [_scan(k) for k in range(10)], times)
    mm = [m.copy() for m in poses]
    for m in mm:
        m[:3, 3] *= 1000
    (tmp_path / "mm.tum").write_text(tum_lines(times, mm))
    assert cli_main(_argv(folder, tmp_path / "mm.tum", tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert "the poses imply a median speed of 1513 m/s between scans" in err
    assert "millimetres? divide the positions by 1000" in err
    # Without times (index names, 10 Hz assumed) the scans' reach tells.
    idx = tmp_path / "idx"
    idx.mkdir()
    for k in range(10):
        write_pcd(idx / f"full{k}.pcd", _scan(k))
    (tmp_path / "mm.txt").write_text("".join(" ".join(map(str, m[:3].ravel())) + "\n" for m in mm))
    assert cli_main(_argv(idx, tmp_path / "mm.txt", tmp_path / "out2")) == 2
    err = capsys.readouterr().err
    assert "consecutive poses are a median 1513 m apart while the scans reach 1" in err
    assert not (tmp_path / "out" / "sequences" / "r0").exists()


def test_quaternions_written_w_x_y_z_are_refused(tmp_path, cli_main, capsys):
    poses, times = _walk()
    folder = _pcd_folder(tmp_path, [_scan(k) for k in range(10)], times)
    lines = []
    for ns, m in zip(times, poses, strict=True):
        x, y, z, w = quaternion_xyzw(m)
        lines.append(f"{ns} {m[0, 3]} {m[1, 3]} {m[2, 3]} {w} {x} {y} {z}")
    (tmp_path / "wxyz.tum").write_text("\n".join(lines) + "\n")
    assert cli_main(_argv(folder, tmp_path / "wxyz.tum", tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert "turned by their poses, their ground is tilted a median" in err
    assert "with the quaternions read as w x y z it is level (0 degrees, 65 % of the" in err
    # --no-checks lets a user who knows better through.
    argv = _argv(folder, tmp_path / "wxyz.tum", tmp_path / "out", "--no-checks")
    assert cli_main(argv) == 0


def test_a_column_major_pose_file_is_refused(tmp_path, cli_main, capsys):
    poses, times = _walk()
    folder = _pcd_folder(tmp_path, [_scan(k) for k in range(10)], times)
    text = "".join(" ".join(f"{v:.12g}" for v in m[:3].T.ravel()) + "\n" for m in poses)
    (tmp_path / "colmajor.txt").write_text(text)
    assert cli_main(_argv(folder, tmp_path / "colmajor.txt", tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert "colmajor.txt: line 1: the pose's 3 x 3 part is not a rotation" in err
    assert "column-major" in err


def test_a_trajectory_that_does_not_move_is_noted(tmp_path, cli_main, capsys):
    _, times = _walk()
    folder = _pcd_folder(tmp_path, [_scan(k) for k in range(10)], times)
    (tmp_path / "still.tum").write_text(tum_lines(times, [pose(0, 0)] * 10))
    assert cli_main(_argv(folder, tmp_path / "still.tum", tmp_path / "out")) == 0
    assert "the poses move only 0 m in x-y over 10 scans" in capsys.readouterr().out


def test_a_nearly_empty_scan_is_skipped_and_refused_as_a_query(tmp_path, cli_main, capsys):
    poses, times = _walk(4)
    scans = [_scan(k) for k in range(4)]
    scans[1] = np.concatenate([GROUND, [[1.0, 2.0, 0.5], [3.0, 1.0, 1.0], [-2.0, 4.0, 0.2]]])
    folder = _pcd_folder(tmp_path, scans, times)
    (tmp_path / "p.tum").write_text(tum_lines(times, poses))
    assert cli_main(_argv(folder, tmp_path / "p.tum", tmp_path / "out")) == 0
    out = capsys.readouterr().out
    assert "wrote 3 submaps from 4 scans" in out and "with too few points left, skipped" in out
    assert f"{times[1]}.pcd: only 3 points left" in out and "min_points = 512" in out


# --- 4. KITTI folders with gaps -----------------------------------------------------------------


def test_kitti_scans_pair_with_the_pose_row_of_their_frame_number(tmp_path, cli_main, capsys):
    frames = (0, 5, 15)
    velo = [pose(2.0 * f, 0.0, 3.0 * f) for f in range(16)]  # frame f at x = 2f
    root = tmp_path / "00"
    (root / "velodyne").mkdir(parents=True)
    for f in frames:
        rows = np.c_[_scan(f), np.zeros(len(_scan(f)))].astype("<f4")
        (root / "velodyne" / f"{f:06d}.bin").write_bytes(rows.tobytes())
    cam = [KITTI_TR @ m @ np.linalg.inv(KITTI_TR) for m in velo]
    (root / "poses.txt").write_text("".join(" ".join(map(str, m[:3].ravel())) + "\n" for m in cam))
    (root / "calib.txt").write_text("Tr: " + " ".join(map(str, KITTI_TR[:3].ravel())) + "\n")
    (root / "times.txt").write_text("".join(f"{0.1 * f:.6e}\n" for f in range(16)))
    out = tmp_path / "out"
    argv = ["prepare-sequence", "--format", "kitti", "--scans", str(root / "velodyne")]
    argv += ["--poses", str(root / "poses.txt"), "--calib", str(root / "calib.txt")]
    argv += ["--times", str(root / "times.txt"), "--out", str(out), "--run", "k", "--single-scan"]
    assert cli_main([*argv, "--frame", "world"]) == 0
    sub = load_benchmark(out, "sequences").run("k").test
    assert sub.timestamps == ("0", "500000", "1500000")  # times.txt rows 0, 5, 15
    assert np.allclose(sub.positions, [[0, 0], [0, 10], [0, 30]], atol=1e-6)  # rows 0, 5, 15
    want = _scan(15)[len(GROUND) :] @ velo[15][:3, :3].T
    want = (want - want.mean(0)) / np.abs(want - want.mean(0)).max()
    got = read_bin(out / sub.folder / "1500000.bin")
    assert np.allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-5)
    assert read_sequence_info(out / "sequences").runs["k"]["pairing"] == "frame number"
    # A frame beyond the poses is refused, naming it.
    (root / "velodyne" / "000016.bin").write_bytes((root / "velodyne" / "000015.bin").read_bytes())
    assert cli_main([*argv[:-3], "--out", str(tmp_path / "o2"), "--run", "k2"]) == 2
    assert "16 rows, but scan 000016.bin is frame 16" in capsys.readouterr().err


def test_times_that_are_frame_numbers_are_noted(tmp_path, cli_main, capsys):
    """KISS-ICP writes 0, 1, 2, ... as TUM times when it has no scan times: 1 Hz."""
    poses, _ = _walk(10, step=0.2)
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(10):
        write_pcd(folder / f"full{k}.pcd", _scan(k))
    lines = tum_lines(range(10), poses).splitlines()  # the times column: 0, 1, 2, ...
    (tmp_path / "kiss.tum").write_text(
        "".join(f"{k}.0000 {line.split(' ', 1)[1]}\n" for k, line in enumerate(lines))
    )
    assert cli_main(_argv(folder, tmp_path / "kiss.tum", tmp_path / "out")) == 0
    out = capsys.readouterr().out
    assert "the scan times imply 1 Hz (a median 1 s between scans)" in out
    assert "are the times frame numbers" in out
