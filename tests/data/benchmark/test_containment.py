"""Nothing is read outside a dataset, and nothing a user wrote is deleted: names from files and
options are plain names, links from a dataset's files stay inside it, and a folder is only
replaced when it holds nothing but what this tool writes."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from tests.eval.helpers import LAYOUT, make_checkpoint, write_dataset
from transloc3d.data.benchmark.files import load_benchmark
from transloc3d.data.benchmark.pickles import read_classic_pickle

RUNS = {"a": [(0.0, 0.0, 0), (0.0, 30.0, 1)], "b": [(1.0, 1.0, 0)]}


@pytest.fixture
def bench(tmp_path):
    return write_dataset(tmp_path / "bench", RUNS)


def _edit_protocol(root, edit):
    path = root / "tiny" / "protocol.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["test"].update(folder="/etc", csv="/etc/passwd"), "test.folder"),
        (lambda d: d["test"].update(csv="/etc/passwd"), "test.csv"),
        (lambda d: d["test"].update(folder="../../../../outside/pointcloud_20m"), "test.folder"),
        (lambda d: d["train"].update(csv="../a/x.csv"), "train.csv"),
        (lambda d: d["test_sets"][0].update(runs=["../../elsewhere"]), "run"),
        (lambda d: d.update(dataset="../tiny"), "dataset"),
    ],
)
def test_a_protocol_naming_paths_outside_is_refused_naming_the_field(bench, edit, field):
    path = _edit_protocol(bench, edit)
    with pytest.raises(ValueError, match=rf"{path}: .*{field}.* is not a plain name") as info:
        load_benchmark(bench, "tiny")
    assert "root:" not in str(info.value)  # nothing of /etc/passwd is read, let alone printed


def test_the_cli_refuses_it_in_one_line_without_reading_the_file(bench, tmp_path, capsys):
    from transloc3d.cli import main

    ckpt = make_checkpoint(tmp_path / "m.pt")
    args = ["eval", "--checkpoint", str(ckpt), "--root", str(bench), "--quiet", "--dataset"]
    assert main([*args, "../x"]) == 2
    assert "no test set '../x' (available: tiny)" in capsys.readouterr().err  # a name, no path
    _edit_protocol(bench, lambda d: d["test"].update(folder="/etc", csv="/etc/passwd"))
    assert main([*args, "tiny"]) == 2
    err = capsys.readouterr().err
    assert "test.folder: '/etc' is not a plain name" in err and "root:" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("what", ["run", "folder", "csv", "submap"])
def test_a_link_leading_out_of_the_dataset_is_refused(bench, tmp_path, what):
    outside = tmp_path / "outside"
    outside.mkdir()
    run = bench / "tiny" / "a"
    if what == "run":  # a run folder of the dataset that is a link to one elsewhere
        run.rename(outside / "a")
        link, target = run, outside / "a"
    else:  # a folder, CSV or submap of a run moved out and linked back in
        inner = {
            "folder": run / LAYOUT.test.folder,
            "csv": run / LAYOUT.test.csv,
            "submap": run / LAYOUT.test.folder / "1000000.bin",
        }[what]
        inner.rename(outside / inner.name)
        link, target = inner, outside / inner.name
    link.symlink_to(target, target_is_directory=target.is_dir())
    with pytest.raises(ValueError, match=rf"{link}: .* leads to .*, outside .*must lie inside"):
        load_benchmark(bench, "tiny")


def test_a_dataset_folder_kept_elsewhere_and_linked_in_works(bench, tmp_path):
    elsewhere = tmp_path / "big_disk" / "tiny"
    elsewhere.parent.mkdir()
    (bench / "tiny").rename(elsewhere)
    (bench / "tiny").symlink_to(elsewhere, target_is_directory=True)
    assert [r.name for r in load_benchmark(bench, "tiny").runs] == ["a", "b"]


def test_classic_pickles_may_only_name_submaps_inside_the_root(tmp_path):
    good = {0: {"query": "tiny/a/pointcloud_20m/1000000.bin", "positives": [1]}}
    for name, query in [("up", "../../etc/passwd"), ("absolute", "/etc/passwd")]:
        data = [{0: {"query": query, "northing": 0.0}}]
        (tmp_path / f"{name}.pickle").write_bytes(pickle.dumps(data))
        with pytest.raises(ValueError, match=rf"{name}.pickle: entry 0/0: query"):
            read_classic_pickle(tmp_path / f"{name}.pickle", root=tmp_path)
    (tmp_path / "good.pickle").write_bytes(pickle.dumps(good))
    assert read_classic_pickle(tmp_path / "good.pickle", root=tmp_path) == good
    assert read_classic_pickle(tmp_path / "up.pickle")  # without a root: the data as it is


# --- writes that would replace a user's folder ---------------------------------------------------


def test_synth_refuses_a_folder_it_did_not_write_and_deletes_nothing(tmp_path):
    from transloc3d.data.synth.generate import generate, preset_config

    cfg = preset_config("mini")
    cfg.runs, cfg.city.route_edges = 2, 1
    mine = tmp_path / "synthetic"
    (mine / "myrun").mkdir(parents=True)
    (mine / "notes.txt").write_text("my notes")
    with pytest.raises(
        ValueError, match=r"holds files this tool did not write \(myrun, notes.txt\)"
    ):
        generate(cfg, tmp_path, workers=1)
    assert (mine / "notes.txt").read_text() == "my notes" and (mine / "myrun").is_dir()
    (mine / "notes.txt").unlink()
    (mine / "myrun").rmdir()
    generate(cfg, tmp_path, workers=1)  # an empty folder is fine
    generate(cfg, tmp_path, workers=1)  # and so is a dataset it wrote
    (mine / "notes.txt").write_text("added later")
    with pytest.raises(ValueError, match=r"notes.txt"):
        generate(cfg, tmp_path, workers=1)
    assert (mine / "notes.txt").read_text() == "added later"


def test_prepare_sequence_names_stay_inside_out_and_user_files_survive(tmp_path, capsys):
    from tests.recordings import pose, write_recording
    from transloc3d.cli import main

    g = np.arange(-12, 12.01, 0.5)
    ground = np.c_[np.repeat(g, len(g)), np.tile(g, len(g)), np.full(len(g) ** 2, -1.7)]
    scans = [
        np.concatenate([ground, np.random.default_rng(k).uniform(-8, 1, (3000, 3))])
        for k in range(3)
    ]
    rec = write_recording(tmp_path / "rec", "pcd", scans, [pose(5.0 * k, 0) for k in range(3)],
                          [10**18 + k * 10**9 for k in range(3)])  # fmt: skip
    out = tmp_path / "out"
    base = ["prepare-sequence", *rec.prepare_args(), "--out", str(out), "--single-scan"]
    for option, value in [("--dataset", "../../escaped"), ("--run", "../r"), ("--dataset", "/x")]:
        args = [*base, "--run", "r"] if option == "--dataset" else base
        assert main([*args, option, value]) == 2
        assert f"{option}: {value!r} is not a plain name" in capsys.readouterr().err
    assert not (tmp_path / "escaped").exists() and not any(tmp_path.glob("**/escaped"))
    assert main([*base, "--run", "r"]) == 0  # what it writes, it may replace
    assert main([*base, "--run", "r"]) == 0
    run = out / "sequences" / "r"
    (run / "labels.txt").write_text("mine")
    capsys.readouterr()
    assert main([*base, "--run", "r"]) == 2
    assert "holds files this tool did not write (labels.txt)" in capsys.readouterr().err
    assert (run / "labels.txt").read_text() == "mine"
