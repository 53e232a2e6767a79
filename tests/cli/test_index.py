"""`transloc3d index build` and `transloc3d index query` end to end, and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.eval.helpers import (
    make_checkpoint,
    prepare_street_sequence,
    street_scan,
    street_world,
    write_dataset,
    write_pcd,
)
from transloc3d.data.benchmark.files import BIN_BYTES
from transloc3d.data.lidar.preprocess import SubmapPreprocess
from transloc3d.retrieval.index import PlaceIndex

RUNS = {
    "a": [(0.0, 0.0, 0), (0.0, 30.0, 1), (0.0, 60.0, 2)],
    "b": [(1.0, 1.0, 0), (1.0, 31.0, 1)],
}


@pytest.fixture
def bench(tmp_path):
    return write_dataset(tmp_path / "bench", RUNS)


@pytest.fixture
def ckpt(tmp_path):
    return make_checkpoint(tmp_path / "m.pt", 0)


def test_build_from_a_test_set_and_query_a_folder(bench, ckpt, tmp_path, cli_main, capsys):
    out = tmp_path / "places.npz"
    args = ["index", "build", "--checkpoint", str(ckpt), "--root", str(bench)]
    assert cli_main([*args, "--dataset", "tiny", "--out", str(out), "--quiet"]) == 0
    assert "5 places" in capsys.readouterr().out
    index = PlaceIndex.load(out)
    assert len(index) == 5 and index.spec.kind == "flat" and index.preprocess is None
    assert [m.run for m in index.metadata] == ["a", "a", "a", "b", "b"]
    assert index.metadata[3].file == "tiny/b/pointcloud_20m/1000000.bin"
    assert index.metadata[3].timestamp == 1_000_000
    np.testing.assert_array_equal(index.positions[3], [1.0, 1.0])

    folder = bench / "tiny" / "b" / "pointcloud_20m"
    q = ["index", "query", "--index", str(out), "--checkpoint", str(ckpt), str(folder)]
    assert cli_main([*q, "-k", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [len(x["matches"]) for x in doc["queries"]] == [2, 2]
    for x in doc["queries"]:
        # Each query file is in the database: it comes first, at distance 0.
        top = x["matches"][0]
        assert top["file"].endswith(x["file"].split("/")[-1]) and top["run"] == "b"
        assert top["distance"] == pytest.approx(0, abs=1e-5)
        assert {"rank", "entry", "distance", "position", "run", "timestamp", "file"} <= set(top)
    assert cli_main([*q, "-k", "3"]) == 0
    table = capsys.readouterr().out
    assert "rank" in table and "distance" in table and table.count("tiny/") >= 6

    # Only some runs, and an approximate kind.
    hnsw = tmp_path / "hnsw.npz"
    more = ["--dataset", "tiny", "--run", "a", "--kind", "hnsw", "--m", "8", "--out", str(hnsw)]
    assert cli_main([*args, *more, "--quiet"]) == 0
    h = PlaceIndex.load(hnsw)
    assert len(h) == 3 and h.spec.kind == "hnsw" and h.spec.m == 8


def test_build_from_a_prepared_sequence_and_query_raw_scans(tmp_path, cli_main, capsys):
    run_dir, xs, _ = prepare_street_sequence(tmp_path, cli_main)
    ckpt = make_checkpoint(tmp_path / "m.pt", 0)
    out = tmp_path / "street.npz"
    args = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(run_dir)]
    assert cli_main([*args, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    index = PlaceIndex.load(out)
    # The preprocessing recorded by prepare-sequence (sequence.json) travels with the index.
    doc = json.loads((run_dir.parent / "sequence.json").read_text())
    assert index.preprocess == SubmapPreprocess.from_dict(doc["config"]["preprocess"])
    assert len(index) == len(xs) and {m.run for m in index.metadata} == {"r0"}

    scans = tmp_path / "queries"
    scans.mkdir()
    world = street_world(np.random.default_rng(0))
    write_pcd(scans / "at30.pcd", street_scan(world, 30.0))
    q = ["index", "query", "--index", str(out), "--checkpoint", str(ckpt), str(scans / "at30.pcd")]
    assert cli_main([*q, "-k", "4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["queries"][0]["matches"]
    assert len(res) == 4 and all(len(m["position"]) == 2 for m in res)


def _cli_error(cli_main, capsys, args) -> str:
    assert cli_main(args) == 2
    return capsys.readouterr().err


def test_query_errors_name_the_file(bench, ckpt, tmp_path, cli_main, capsys):
    out = tmp_path / "places.npz"
    build = ["index", "build", "--checkpoint", str(ckpt), "--root", str(bench), "--dataset"]
    assert cli_main([*build, "tiny", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    sub = bench / "tiny" / "a" / "pointcloud_20m" / "1000000.bin"

    def query(index, checkpoint, cloud):
        return [
            "index",
            "query",
            "--index",
            str(index),
            "--checkpoint",
            str(checkpoint),
            str(cloud),
        ]

    other = make_checkpoint(tmp_path / "other.pt", 1)
    err = _cli_error(cli_main, capsys, query(out, other, sub))
    assert str(out) in err and "other weights" in err and "other.pt" in err

    nan = tmp_path / "nan.bin"
    pts = np.fromfile(sub, "<f8").reshape(-1, 3)
    pts[3] = np.nan
    pts.astype("<f8").tofile(nan)
    assert nan.stat().st_size == BIN_BYTES
    assert str(nan) in _cli_error(cli_main, capsys, query(out, ckpt, nan))

    empty = tmp_path / "empty.bin"  # a KITTI scan with no points
    empty.write_bytes(b"")
    err = _cli_error(cli_main, capsys, query(out, ckpt, empty))
    assert f"{empty}: the cloud has no points" in err

    # Raw scans need the preprocessing, which an index of prepared submaps does not hold.
    kitti = tmp_path / "scan.bin"
    np.full((100, 4), 3.0, "<f4").tofile(kitti)
    err = _cli_error(cli_main, capsys, query(out, ckpt, kitti))
    assert str(kitti) in err and "no preprocessing" in err

    data = out.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) - 100])
    err = _cli_error(cli_main, capsys, query(cut, ckpt, sub))
    assert f"{cut}: not a readable place index" in err

    empty_index = tmp_path / "none.npz"
    PlaceIndex(16, model_hash="m", checkpoint_hash="c").save(empty_index)
    err = _cli_error(cli_main, capsys, query(empty_index, ckpt, sub))
    assert f"{empty_index}: the database is empty" in err

    err = _cli_error(cli_main, capsys, query(out, ckpt, tmp_path / "nowhere.pcd"))
    assert "nowhere.pcd" in err


def test_build_errors(bench, ckpt, tmp_path, cli_main, capsys):
    base = ["index", "build", "--checkpoint", str(ckpt), "--out", str(tmp_path / "i.npz")]
    err = _cli_error(cli_main, capsys, [*base, "--root", str(bench), "--dataset", "oxford"])
    assert "no test set 'oxford'" in err
    err = _cli_error(
        cli_main, capsys, [*base, "--root", str(bench), "--dataset", "tiny", "--run", "zz"]
    )
    assert "no run zz" in err
    err = _cli_error(cli_main, capsys, [*base, "--sequence", str(tmp_path)])
    assert str(tmp_path) in err and "prepare-sequence" in err
    assert not (tmp_path / "i.npz").exists()


def _street_index(tmp_path, cli_main, *options):
    """The street sequence prepared and indexed by a random tiny model: (index, checkpoint)."""
    run_dir, _, _ = prepare_street_sequence(tmp_path, cli_main)
    ckpt = make_checkpoint(tmp_path / "m.pt", 0)
    out = tmp_path / "street.npz"
    args = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(run_dir)]
    assert cli_main([*args, "--out", str(out), "--quiet", *options]) == 0
    return out, ckpt


def test_query_marks_known_and_unknown_places(tmp_path, cli_main, capsys):
    out, ckpt = _street_index(tmp_path, cli_main, "--max-distance", "0.001")
    text = capsys.readouterr().out
    assert "frame: sensor: each submap in the frame of its own central scan" in text
    assert "match threshold 0.001 (set by hand (index build --max-distance))" in text
    world = street_world(np.random.default_rng(0))
    scans = tmp_path / "q"
    scans.mkdir()
    write_pcd(scans / "at30.pcd", street_scan(world, 30.0))  # a place of the database
    write_pcd(scans / "at35.pcd", street_scan(world, 35.0))  # between two places
    q = ["index", "query", "--index", str(out), "--checkpoint", str(ckpt), str(scans), "-k", "1"]
    assert cli_main([*q, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["threshold"] == 0.001 and doc["frame"] == "sensor"
    assert [x["matches"][0]["known"] for x in doc["queries"]] == [True, False]
    assert cli_main(q) == 0
    table = capsys.readouterr().out
    assert "at35.pcd  (not a known place: the nearest is beyond the match threshold)" in table
    assert cli_main([*q, "--json", "--max-distance", "100"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [x["matches"][0]["known"] for x in doc["queries"]] == [True, True]


def test_query_from_stdin_answers_each_line(tmp_path, cli_main, capsys, monkeypatch):
    import io

    out, ckpt = _street_index(tmp_path, cli_main)
    capsys.readouterr()
    world = street_world(np.random.default_rng(0))
    write_pcd(tmp_path / "at30.pcd", street_scan(world, 30.0))
    lines = f"{tmp_path / 'at30.pcd'}\n\n{tmp_path / 'missing.pcd'}\n{tmp_path / 'at30.pcd'}\n"
    monkeypatch.setattr("sys.stdin", io.StringIO(lines))
    q = ["index", "query", "--index", str(out), "--checkpoint", str(ckpt), "--stdin", "--json"]
    assert cli_main([*q, "-k", "1"]) == 0
    got, err = capsys.readouterr()
    answers = [json.loads(line) for line in got.splitlines()]
    assert len(answers) == 2 and answers[0] == answers[1]  # one bad line does not end it
    assert answers[0]["matches"][0]["distance"] == pytest.approx(0, abs=1e-5)
    assert "missing.pcd" in err
