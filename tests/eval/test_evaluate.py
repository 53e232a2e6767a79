"""evaluate_checkpoints and `transloc3d eval` against a brute-force oracle, and the cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.eval.helpers import make_checkpoint, place_cloud, write_dataset
from transloc3d.data.benchmark.files import write_bin, write_locations_csv
from transloc3d.data.benchmark.protocol import build_test_sets
from transloc3d.eval.evaluate import (
    _write_cache,
    descriptor_cache_key,
    descriptor_cache_path,
    evaluate_checkpoint,
    evaluate_checkpoints,
)
from transloc3d.models.checkpoint import read_checkpoint

# Places 30 m apart, so a submap's true neighbours (<= 25 m) are the same place only; run c
# also has place 9, 300 m away from everything: never counted as a query.
RUNS = {
    "a": [(0.0, 0.0, 0), (0.0, 30.0, 1), (0.0, 60.0, 2), (0.0, 90.0, 3)],
    "b": [(1.0, 1.0, 0), (1.0, 31.0, 1), (1.0, 61.0, 2)],
    "c": [(0.0, 59.0, 2), (0.0, 88.0, 3), (0.0, 2.0, 0), (0.0, 300.0, 9)],
}


# Two runs of two submaps, for the tests that evaluate many times: b's second is 300 m away.
SMALL = {"a": [(0.0, 0.0, 0), (0.0, 30.0, 1)], "b": [(1.0, 1.0, 0), (0.0, 300.0, 9)]}


@pytest.fixture
def bench(tmp_path):
    return write_dataset(tmp_path / "bench", SMALL)


@pytest.fixture
def ckpts(tmp_path):
    return make_checkpoint(tmp_path / "a.pt", 0), make_checkpoint(tmp_path / "b.pt", 1)


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One benchmark, two checkpoints and their evaluation, for the tests that only read."""
    tmp = tmp_path_factory.mktemp("shared")
    root = write_dataset(tmp / "bench", RUNS)
    ckpts = make_checkpoint(tmp / "a.pt", 0), make_checkpoint(tmp / "b.pt", 1)
    return root, ckpts, evaluate_checkpoints(list(ckpts), root, ["tiny"], batch_size=3)


def oracle(ckpt_path: Path, root: Path) -> tuple[float, float, np.ndarray, dict]:
    """The protocol by brute force: embed each file alone, rank every database by numpy."""
    model = read_checkpoint(ckpt_path).build_model()
    runs = sorted(p.name for p in (root / "tiny").iterdir() if p.is_dir())
    desc, pos = {}, {}
    for r in runs:
        rows = np.loadtxt(
            root / "tiny" / r / "pointcloud_locations_20m.csv", delimiter=",", skiprows=1, ndmin=2
        )
        clouds = [
            torch.from_numpy(
                np.fromfile(root / "tiny" / r / "pointcloud_20m" / f"{int(t)}.bin", "<f8").reshape(
                    -1, 3
                )
            ).float()
            for t in rows[:, 0]
        ]
        desc[r] = np.stack([model.embed([c])[0].numpy() for c in clouds]).astype(np.float64)
        pos[r] = rows[:, 1:]
    curves, one_pct, pairs = [], [], {}
    for d in runs:
        for q in runs:
            if d == q:
                continue
            firsts = []
            for i in range(len(desc[q])):
                true = np.flatnonzero(np.linalg.norm(pos[d] - pos[q][i], axis=1) <= 25.0)
                if len(true) == 0:
                    continue
                dist = np.linalg.norm(desc[d] - desc[q][i], axis=1)
                order = np.argsort(dist, kind="stable")
                firsts.append(min(int(np.flatnonzero(order == t)[0]) for t in true))
            if not firsts:
                pairs[(d, q)] = 0
                continue
            firsts = np.array(firsts)
            k = max(round(len(desc[d]) / 100), 1)
            curves.append([(firsts < n).mean() for n in range(1, 26)])
            one_pct.append((firsts < k).mean())
            pairs[(d, q)] = len(firsts)
    curve = 100 * np.mean(curves, axis=0)
    return curve[0], 100 * np.mean(one_pct), curve, pairs


def test_evaluate_matches_the_brute_force_oracle(shared):
    root, ckpts, ev = shared
    for path, res in zip(ckpts, ev.checkpoints, strict=True):
        d = res.datasets["tiny"]
        ar1, ar1pct, curve, pairs = oracle(path, root)
        assert d.ar_1 == pytest.approx(ar1) and d.ar_1pct == pytest.approx(ar1pct)
        np.testing.assert_allclose(d.recall_at_n, curve)
        assert {(p.database_run, p.query_run): p.queries for p in d.pairs} == pairs
        assert d.runs == ["a", "b", "c"] and len(d.pairs) == 6
        assert res.hash == read_checkpoint(path).hash and d.protocol_key


def test_cache_is_reused_and_never_stale(bench, ckpts, tmp_path):
    off = evaluate_checkpoint(ckpts[0], bench, use_cache=False, cache_dir=tmp_path / "c")
    assert off.datasets["tiny"].cache_path is None and not (tmp_path / "c").exists()

    d1 = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    assert not d1.from_cache and d1.cache_path.is_file()
    assert d1.cache_path.parent == bench / ".transloc3d_cache" / "descriptors"
    assert d1.ar_1 == off.datasets["tiny"].ar_1
    again = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    assert again.from_cache and again.ar_1 == d1.ar_1
    np.testing.assert_array_equal(again.recall_at_n, d1.recall_at_n)

    # Another checkpoint: its own cache entry.
    other = evaluate_checkpoint(ckpts[1], bench).datasets["tiny"]
    assert not other.from_cache and other.cache_path != d1.cache_path

    def fresh():
        return evaluate_checkpoint(ckpts[0], bench, use_cache=False).datasets["tiny"]

    # A submap rewritten with other content: same file name, same size, new descriptors.
    f = bench / "tiny" / "b" / "pointcloud_20m" / "1000000.bin"
    write_bin(f, place_cloud(7, "b"))
    changed = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    assert not changed.from_cache
    np.testing.assert_array_equal(changed.recall_at_n, fresh().recall_at_n)

    # A moved CSV position changes the protocol key, hence the cache entry.
    csv = bench / "tiny" / "b" / "pointcloud_locations_20m.csv"
    write_locations_csv(csv, ["1000000", "2000000"], np.array([(1.0, 1.0), (0.0, 31.0)]))
    moved = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    assert not moved.from_cache and moved.protocol_key != changed.protocol_key
    assert sum(p.queries for p in moved.pairs) > sum(p.queries for p in changed.pairs)

    # A corrupt cache file is recomputed, not trusted.
    moved.cache_path.write_bytes(b"not an npz")
    redo = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    assert not redo.from_cache and redo.ar_1 == moved.ar_1


def test_cache_of_another_device_is_never_read(bench, ckpts):
    # A GPU's descriptors differ from the CPU's at rounding level: a CPU evaluation must not
    # read them. Plant descriptors under the CUDA key and name that would rank everything wrong.
    ckpt = read_checkpoint(ckpts[0])
    sets = build_test_sets(bench, "tiny")
    cuda_path = descriptor_cache_path(sets, ckpt.hash, device="cuda")
    assert cuda_path != descriptor_cache_path(sets, ckpt.hash) and cuda_path.stem.endswith("-cuda")
    assert descriptor_cache_key(ckpt.hash, sets, "cuda") != descriptor_cache_key(ckpt.hash, sets)
    size = ckpt.build_model().descriptor_size
    planted = [np.full((len(f), size), float(i)) for i, f in enumerate(sets.db_files)]
    _write_cache(cuda_path, descriptor_cache_key(ckpt.hash, sets, "cuda"), planted)

    cpu = evaluate_checkpoint(ckpts[0], bench).datasets["tiny"]
    fresh = evaluate_checkpoint(ckpts[0], bench, use_cache=False).datasets["tiny"]
    assert not cpu.from_cache and cpu.cache_path != cuda_path
    np.testing.assert_array_equal(cpu.recall_at_n, fresh.recall_at_n)
    assert evaluate_checkpoint(ckpts[0], bench).datasets["tiny"].from_cache  # its own entry


def test_several_checkpoints_table_and_curves(shared):
    ev = shared[2]
    assert ev.labels() == ["a.pt", "b.pt"]
    lines = ev.table().splitlines()
    assert "tiny" in lines[0] and "AR@1" in lines[1] and "AR@1%" in lines[1]
    for line, ck in zip(lines[2:], ev.checkpoints, strict=True):
        d = ck.datasets["tiny"]
        assert line.split() == [Path(ck.checkpoint).name, f"{d.ar_1:.1f}", f"{d.ar_1pct:.1f}"]
    assert set(ev.recall_curves()) == {"a.pt", "b.pt"}


def test_unknown_test_set_names_the_root_and_what_exists(shared):
    root, ckpts, _ = shared
    with pytest.raises(ValueError, match=r"no test set 'oxford' \(available: tiny\)"):
        evaluate_checkpoints([ckpts[0]], root, ["oxford"])


def test_cli_eval_table_json_and_plot(shared, tmp_path, cli_main, capsys):
    root, ckpts, ev = shared
    out_json, out_png = tmp_path / "m.json", tmp_path / "r.png"
    args = ["eval", "--checkpoint", str(ckpts[0]), str(ckpts[1]), "--root", str(root)]
    args += ["--dataset", "tiny", "--json", str(out_json), "--plot", str(out_png), "--quiet"]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[:4] == ev.table().splitlines()
    assert out.count("read from the cache") == 2  # the fixture computed them
    doc = json.loads(out_json.read_text())
    assert doc["format"] == "transloc3d.eval" and doc["datasets"] == ["tiny"]
    for ck, res in zip(doc["checkpoints"], ev.checkpoints, strict=True):
        assert ck["hash"] == res.hash and ck["checkpoint"] == str(res.checkpoint)
        assert "run_config" in ck and ck["model_config"]["name"] == "minkloc3d"
        t, want = ck["datasets"]["tiny"], res.datasets["tiny"]
        assert t["ar_1"] == pytest.approx(want.ar_1)
        assert t["ar_1pct"] == pytest.approx(want.ar_1pct)
        np.testing.assert_allclose(t["recall_at_n"], want.recall_at_n)
        assert len(t["recall_at_n"]) == 25 and t["protocol_key"] == want.protocol_key
        rows = [(p["database_run"], p["query_run"], p["queries"], p["ar_1"]) for p in t["pairs"]]
        assert rows == [
            (p.database_run, p.query_run, p.queries, None if p.ar_1 is None else 100 * p.ar_1)
            for p in want.pairs
        ]
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_eval_bad_checkpoint_names_the_file(bench, tmp_path, cli_main, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    assert cli_main(["eval", "--checkpoint", str(bad), "--root", str(bench)]) == 2
    assert str(bad) in capsys.readouterr().err


def test_cli_eval_on_a_synth_mini_benchmark(tmp_path, ckpts, cli_main, capsys):
    root = tmp_path / "synth"
    assert cli_main(["synth", "--out", str(root), "--preset", "mini", "--workers", "1"]) == 0
    args = ["eval", "--checkpoint", str(ckpts[0]), "--root", str(root), "--dataset", "synthetic"]
    assert cli_main([*args, "--quiet", "--json", str(tmp_path / "s.json")]) == 0
    doc = json.loads((tmp_path / "s.json").read_text())
    syn = doc["checkpoints"][0]["datasets"]["synthetic"]
    assert syn["pairs_counted"] > 0 and 0 <= syn["ar_1"] <= 100
