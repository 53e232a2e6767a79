"""Reading and validating the benchmark layout; corrupt inputs give errors naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from transloc3d.data.benchmark.files import (
    BenchmarkError,
    load_benchmark,
    read_bin,
    validate_bins,
    write_bin,
)
from transloc3d.data.benchmark.layout import DatasetLayout

N0, E0 = 5735000.0, 621000.0


@pytest.fixture
def root(bench_writer):
    bench_writer("oxford", "run_a", [(N0, E0), (N0 + 5, E0)], [(N0, E0)])
    return bench_writer("oxford", "run_b", [(N0 + 1, E0)], [(N0 + 1, E0)])


def _bin(root, run="run_a", ts="1000"):
    return root / "oxford" / run / "pointcloud_20m_10overlap" / f"{ts}.bin"


def test_valid_benchmark_reads_back(root):
    bench = load_benchmark(root, "oxford")
    assert validate_bins(bench) == 5
    pts = read_bin(_bin(root))
    assert pts.shape == (4096, 3) and pts.dtype == np.float64
    assert np.array_equal(pts, np.fromfile(_bin(root), dtype="<f8").reshape(4096, 3))
    run = bench.run("run_a").train
    assert run.timestamps == ("1000", "1001")
    assert run.positions.tolist() == [[N0, E0], [N0 + 5, E0]]


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda b: b[:-100], r"98204 bytes, expected 98304 .*truncated"),
        (lambda b: np.zeros((4096, 3), np.float32).tobytes(), r"49152 bytes.*float32"),
        (lambda b: b[:-24], r"4095 points of float64"),
        (lambda b: np.full((4096, 3), np.nan).tobytes(), r"12288 non-finite value\(s\)"),
        (lambda b: b[:-8] + np.float64(1.5).tobytes(), r"outside \[-1, 1\], first 1.5"),
        (lambda b: b[:-8] + np.float64(-np.inf).tobytes(), r"1 non-finite .*point 4095 axis 2"),
    ],
)
def test_corrupt_bin_is_an_error_naming_the_file(root, corrupt, message):
    path = _bin(root, "run_b")
    path.write_bytes(corrupt(path.read_bytes()))
    bench = load_benchmark(root, "oxford")  # sizes and contents are checked by validate_bins
    with pytest.raises(BenchmarkError, match=message) as info:
        validate_bins(bench)
    assert str(path) in str(info.value) and len(info.value.problems) == 1
    with pytest.raises(ValueError, match=message):
        read_bin(path)


def test_bin_without_csv_row_names_the_file(root):
    orphan = _bin(root, "run_a", "1234")
    write_bin(orphan, np.zeros((4096, 3)))
    with pytest.raises(BenchmarkError, match=r"1234.bin: has no row in .*run_a/pointcloud_loc"):
        load_benchmark(root, "oxford")


def test_csv_row_without_file_names_the_file(root):
    _bin(root, "run_a", "1001").unlink()
    with pytest.raises(BenchmarkError, match=r"run_a/pointcloud_20m_10overlap/1001.bin: listed"):
        load_benchmark(root, "oxford")


@pytest.mark.parametrize(
    "text, message",
    [
        ("timestamp,northing\n1000,1.0\n", r"lacks column\(s\) easting"),
        ("timestamp,northing,easting\n1000,1.0\n", r"line 2: 2 fields, expected 3"),
        ("timestamp,northing,easting\n1000,abc,1.0\n", r"line 2: northing/easting 'abc'"),
        ("timestamp,northing,easting\n1000,nan,1.0\n", r"line 2: non-finite position"),
        ("timestamp,northing,easting\n1000,1,1\n1000,2,2\n", r"line 3: duplicate timestamp"),
        ("timestamp,northing,easting\n10.5,1,1\n", r"line 2: timestamp '10.5' is not an integer"),
        ("", r"empty CSV"),
    ],
)
def test_malformed_csv_names_file_and_line(root, text, message):
    csv = root / "oxford/run_b/pointcloud_locations_20m.csv"
    csv.write_text(text)
    with pytest.raises(BenchmarkError, match=message) as info:
        load_benchmark(root, "oxford")
    assert str(csv) in str(info.value)


def test_missing_dataset_csv_and_folder(root, tmp_path):
    with pytest.raises(FileNotFoundError, match="inhouse_datasets: dataset folder not found"):
        load_benchmark(root, "inhouse")
    (root / "oxford/run_b/pointcloud_locations_20m.csv").unlink()
    with pytest.raises(BenchmarkError, match=r"run_b/pointcloud_locations_20m.csv: missing CSV"):
        load_benchmark(root, "oxford")


def test_unknown_run_in_protocol_names_the_file(root, cli_main):
    from transloc3d.data.benchmark.layout import load_protocol_file

    ds = root / "mine"
    ds.mkdir()
    (ds / "r1").mkdir()
    doc = {
        "dataset": "mine",
        "train": {"folder": "a", "csv": "a.csv"},
        "test": {"folder": "b", "csv": "b.csv"},
        "test_sets": [{"name": "mine", "runs": ["r1", "r9"]}],
    }
    (ds / "protocol.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"mine/protocol.json: 'mine' names unknown run 'r9'"):
        load_protocol_file(ds / "protocol.json")
    assert cli_main(["prepare", "--root", str(root), "--quick", "--no-pickles"]) == 2


def test_write_bin_refuses_bad_clouds(tmp_path):
    with pytest.raises(ValueError, match="refusing"):
        write_bin(tmp_path / "x.bin", np.zeros((4095, 3)))
    with pytest.raises(ValueError, match="outside"):
        write_bin(tmp_path / "x.bin", np.full((4096, 3), 2.0))
    assert not (tmp_path / "x.bin").exists()


def test_prepare_cli_counts_and_pickles(bench_writer, tmp_path, capsys, cli_main):
    from transloc3d.data.benchmark.layout import FolderSpec, Region, write_protocol_file

    layout = DatasetLayout("mine", FolderSpec("tr", "tr.csv"), FolderSpec("te", "te.csv"))
    for k in range(3):
        root = bench_writer(
            "mine", f"r{k}", [(0.0, 0), (5.0 + k, 0), (300.0, 0)], [(0.0, 0), (300.0, 0)], layout
        )
    write_protocol_file(
        root / "mine/protocol.json",
        layout,
        (Region(300.0, 0.0, 20.0),),
        [{"name": "mine_train", "runs": "all_but_last"}],
        [{"name": "mine_test", "runs": ["r0", "r1", "r2"]}],
    )
    args = ["prepare", "--root", str(root), "--cache-dir", str(tmp_path / "c")]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert "mine: 3 runs, 15 submaps valid" in out
    # runs r0, r1 (not the last); the rows at 300 m are inside the region
    assert "training mine_train: 4 submaps from 2 runs" in out
    assert "split val: 2 submaps, runs mine/r1" in out
    assert "test mine_test: 3 runs, 6 (database, query) pairs" in out
    assert (root / "training_queries_mine_train.pickle").is_file()
    assert (root / "mine_test_evaluation_query.pickle").is_file()
    (root / "mine/r2/te/1000.bin").write_bytes(b"\0" * 10)
    assert cli_main(args + ["--no-pickles"]) == 2
    assert "mine/r2/te/1000.bin: 10 bytes" in capsys.readouterr().err


def test_prepare_partial_oxford_fails_on_the_run_list(root, capsys, cli_main):
    assert cli_main(["prepare", "--root", str(root), "--quick", "--no-pickles"]) == 2
    assert "run index 5 but" in capsys.readouterr().err
