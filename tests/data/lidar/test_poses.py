"""Own-LiDAR pose files, the order and times of scans from their names, and matching scans to
poses by time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from transloc3d.data.lidar import poses as P


def test_pose_files(tmp_path):
    (tmp_path / "k.txt").write_text("1 0 0 5 0 1 0 6 0 0 1 7\n")
    pf = P.read_poses(tmp_path / "k.txt")
    assert (
        pf.layout == "kitti" and pf.times_ns is None and np.allclose(pf.mats[0][:3, 3], [5, 6, 7])
    )
    # TUM, 90 degrees about z; the time is parsed exactly to the nanosecond
    q = "0 0 0.7071067811865476 0.7071067811865476"
    (tmp_path / "t.txt").write_text(f"# t x y z qx qy qz qw\n1571647000.123456789 1 2 3 {q}\n")
    pf = P.read_poses(tmp_path / "t.txt")
    assert pf.layout == "tum" and pf.times_ns.tolist() == [1571647000123456789]
    assert np.allclose(pf.mats[0][:3, :3] @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(pf.mats[0][:3, 3], [1, 2, 3])
    (tmp_path / "m.txt").write_text(" ".join(map(str, np.eye(4).ravel())) + "\n")
    assert P.read_poses(tmp_path / "m.txt").layout == "matrix"
    for name, text, message in [
        ("bad.txt", "1 2 3\n", r"bad.txt: line 1: 3 values"),
        ("mix.txt", "1 0 0 5 0 1 0 6 0 0 1 7\n0 1 2 3 0 0 0 1\n", r"mix.txt: line 2: 8 values"),
        ("nan.txt", "1 0 0 nan 0 1 0 6 0 0 1 7\n", r"nan.txt: line 1: non-finite"),
        ("q0.txt", "0 1 2 3 0 0 0 0\n", r"q0.txt: line 1: zero quaternion"),
        ("row.txt", " ".join(["1"] * 16) + "\n", "last row"),
        ("empty.txt", "# nothing\n", "empty.txt: no poses"),
    ]:
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=message):
            P.read_poses(tmp_path / name)


def _names(tmp_path, names):
    return P.order_scans([Path(tmp_path / n) for n in names], tmp_path)


def test_unpadded_names_sort_numerically(tmp_path):
    names = [f"{k}.pcd" for k in range(12)]
    shuffled = [names[i] for i in np.random.default_rng(0).permutation(12)]
    got = _names(tmp_path, shuffled)
    assert [f.name for f in got.files] == names  # 0, 1, 2, ..., not 0, 1, 10, 11, 2
    assert got.kind == "index" and got.times_ns is None
    got = _names(tmp_path, ["full10.pcd", "full2.pcd", "full0.pcd", "full176.pcd"])
    assert [f.name for f in got.files] == ["full0.pcd", "full2.pcd", "full10.pcd", "full176.pcd"]
    # zero-padded numbers are indices whatever their length
    got = _names(tmp_path, ["0000000002.bin", "0000000001.bin"])
    assert got.kind == "index" and [f.name for f in got.files] == [
        "0000000001.bin",
        "0000000002.bin",
    ]


T0, NS = (
    1571647000,
    1571647000 * 10**9,
)  # a Unix time in seconds (2019); c_<s>_<ns> is Newer College's naming


@pytest.mark.parametrize(
    ("later", "earlier", "ns"),
    [
        (f"{T0}.25", f"{T0}.1", (T0 * 10**9 + 10**8, T0 * 10**9 + 25 * 10**7)),  # seconds
        (f"{T0}200", f"{T0}100", (T0 * 10**9 + 10**8, T0 * 10**9 + 2 * 10**8)),  # ms
        (f"{T0}000200", f"{T0}000100", (T0 * 10**9 + 10**5, T0 * 10**9 + 2 * 10**5)),  # us
        (f"{T0}000000002", f"{T0}000000001", (T0 * 10**9 + 1, T0 * 10**9 + 2)),  # ns
        (f"c_{T0 + 1}_000000001", f"c_{T0}_900000000", (NS + 9 * 10**8, NS + 10**9 + 1)),
        ("12.5", "3.05", (3050000000, 12500000000)),  # seconds from the start
    ],
)  # fmt: skip
def test_timestamp_names(tmp_path, later, earlier, ns):
    got = _names(tmp_path, [f"{later}.pcd", f"{earlier}.pcd"])
    assert got.kind == "timestamp" and got.times_ns.tolist() == list(ns)
    assert [f.name for f in got.files] == [f"{earlier}.pcd", f"{later}.pcd"]


@pytest.mark.parametrize(
    ("names", "message"),
    [
        (["a1.pcd", "b2.pcd"], "mixed scan names"),
        (["5.pcd", "1571647000.5.pcd"], "mixed scan names"),
        (["scan.pcd", "1.pcd"], r"scan.pcd \(no number at the end"),
        (["01.pcd", "1.pcd"], "01.pcd and 1.pcd have the same number"),
        (["12345678901.pcd"], "11 digits is neither an index"),
    ],
)
def test_ambiguous_names_are_refused(tmp_path, names, message):
    with pytest.raises(ValueError, match=message):
        _names(tmp_path, names)


def _pose(x, yaw_deg):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3] = x
    return m


def test_poses_at_interpolates_within_tolerance():
    s = 10**9
    poses = np.stack([_pose(10.0, 90), _pose(0.0, 0)])  # given out of time order
    times = np.array([s, 0])
    scan = np.array([s // 4, s, 2 * s + 1, -s // 10])
    m = P.poses_at(times, poses, scan, s)
    assert m.ok.tolist() == [True, True, False, True]
    assert np.allclose(m.mats[0], _pose(2.5, 22.5))  # a quarter of the way, in x and in yaw
    assert np.allclose(m.mats[1], _pose(10.0, 90))  # exact
    assert np.allclose(m.mats[3], _pose(0.0, 0))  # before the first pose: the nearest
    assert m.gap_ns.tolist() == [s // 4, 0, s + 1, s // 10]
    # Only the pose before is within 0.5 s: it is used as is.
    m = P.poses_at(times, poses, np.array([s // 4]), s // 2)
    assert m.ok.tolist() == [True] and np.allclose(m.mats[0], _pose(0.0, 0))
