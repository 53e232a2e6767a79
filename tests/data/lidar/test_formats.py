"""Own-LiDAR scan readers: PCD (every encoding, through pypcd4), PLY and KITTI scans."""

from __future__ import annotations

import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from transloc3d.data.lidar import formats as F

PTS = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 7.0], [0.0, -1.0, 2.5]])


def _grid_cloud():
    """600 points on a grid (compressible, so pypcd4 really writes binary_compressed), one NaN
    point and one (0, 0, 0) no-return, with an intensity field."""
    g = np.arange(600, dtype=np.float32)
    pts = np.c_[g % 20, g // 20, np.full(600, 1.5, np.float32), np.ones(600, np.float32)]
    pts[7, 1] = np.nan
    pts[11, :3] = 0
    return pts.astype(np.float32)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_every_encoding(tmp_path, encoding):
    pts = _grid_cloud()
    path = tmp_path / f"{encoding}.pcd"
    PointCloud.from_xyzi_points(pts).save(path, encoding=Encoding(encoding))
    header = path.read_bytes()[:400].decode("ascii", "replace")
    assert f"DATA {encoding}\n" in header
    got = F.read_pcd(path)
    expected = np.delete(pts[:, :3], [7, 11], axis=0).astype(np.float64)
    assert got.dtype == np.float64 and np.array_equal(got, expected)


def test_pcd_errors_name_the_file(tmp_path):
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\n"
    head += "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\n"
    (tmp_path / "ok.pcd").write_bytes(
        (head + "DATA binary\n").encode() + PTS.astype("<f4").tobytes()
    )
    assert np.allclose(F.read_pcd(tmp_path / "ok.pcd"), PTS)
    (tmp_path / "cut.pcd").write_bytes((head + "DATA binary\n").encode() + b"\0" * 20)
    with pytest.raises(ValueError, match=r"cut.pcd: the PCD header claims 3 points, the data"):
        F.read_pcd(tmp_path / "cut.pcd")
    noz = head.replace("FIELDS x y z", "FIELDS x y w")
    (tmp_path / "noz.pcd").write_bytes(
        (noz + "DATA binary\n").encode() + PTS.astype("<f4").tobytes()
    )
    with pytest.raises(ValueError, match=r"noz.pcd: PCD fields \['x', 'y', 'w'\] lack z"):
        F.read_pcd(tmp_path / "noz.pcd")


def test_ply_ascii_and_binary(tmp_path):
    head = "ply\nformat {}\nelement vertex 3\nproperty float x\nproperty float y\n"
    head += "property double z\nproperty uchar red\nelement face 0\n"
    head += "property list uchar int vertex_indices\nend_header\n"
    text = "\n".join(f"{a} {b} {c} 7" for a, b, c in PTS)
    (tmp_path / "a.ply").write_text(head.format("ascii 1.0") + text + "\n")
    assert np.allclose(F.read_ply(tmp_path / "a.ply"), PTS)
    rec = np.zeros(3, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f8"), ("r", "u1")])
    rec["x"], rec["y"], rec["z"] = PTS.T
    (tmp_path / "b.ply").write_bytes(head.format("binary_big_endian 1.0").encode() + rec.tobytes())
    assert np.allclose(F.read_ply(tmp_path / "b.ply"), PTS)


def test_kitti_scan(tmp_path):
    scan = np.c_[PTS, [0.1, 0.2, 0.3]].astype("<f4")
    (tmp_path / "0.bin").write_bytes(scan.tobytes())
    assert np.allclose(F.read_kitti_scan(tmp_path / "0.bin"), PTS)
    (tmp_path / "v.bin").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="v.bin: 20 bytes"):
        F.read_kitti_scan(tmp_path / "v.bin")


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize(("change", "held"), [("fewer", 4500), ("more", 5500)])
def test_a_pcd_whose_header_and_data_disagree_is_refused(tmp_path, encoding, change, held):
    """A file cut short at a point boundary, or one whose header claims fewer points than it
    holds: both would pass for another scan without a word."""
    from pypcd4 import Encoding, PointCloud

    pts = np.random.default_rng(0).uniform(-5, 5, (held, 3)).astype(np.float32)
    PointCloud.from_xyz_points(pts).save(tmp_path / "a.pcd", encoding=Encoding(encoding))
    raw = (tmp_path / "a.pcd").read_bytes()
    for key in (b"WIDTH", b"POINTS"):  # the header says 100 points
        raw = raw.replace(key + b" " + str(held).encode(), key + b" 100")
    (tmp_path / "lying.pcd").write_bytes(raw)
    with pytest.raises(
        ValueError, match=rf"lying.pcd: the PCD header claims 100 points, the data holds {held}"
    ):
        F.read_pcd(tmp_path / "lying.pcd")
    assert F.read_pcd(tmp_path / "a.pcd").shape == (held, 3)  # the honest file reads


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
@pytest.mark.parametrize("held", [2, 4])
def test_a_ply_whose_header_and_data_disagree_is_refused(tmp_path, fmt, held):
    pts = np.tile(PTS, (2, 1))[:held]
    head = f"ply\nformat {fmt} 1.0\nelement vertex 3\n"
    head += "property float x\nproperty float y\nproperty float z\nend_header\n"
    if fmt == "ascii":
        body = "".join(f"{a} {b} {c}\n" for a, b, c in pts).encode()
    else:
        body = pts.astype("<f4").tobytes()
    (tmp_path / "lying.ply").write_bytes(head.encode() + body)
    with pytest.raises(
        ValueError, match=rf"lying.ply: the PLY header claims 3 vertices.*holds {held}"
    ):
        F.read_ply(tmp_path / "lying.ply")
