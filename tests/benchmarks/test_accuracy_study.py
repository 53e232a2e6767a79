"""The accuracy studies' statistics (benchmarks/accuracy.py), on hand-worked seeds."""

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import accuracy  # noqa: E402
import report  # noqa: E402


def _runs(ar):
    return {
        str(seed): {
            "test_ar_1": a,
            "test_ar_1pct": a + 1,
            "random_test_ar_1": 10.0,
            "val_ar_1_best": a + 5,
        }
        for seed, a in enumerate(ar)
    }


def test_summarise_hand_worked():
    runs = {
        "TransLoc3D": _runs([50.0, 52.0, 54.0]),  # mean 52, sd 2
        "w/o ARF": _runs([40.0, 41.0, 42.0]),  # mean 41, sd 1: -11 against a spread of 3
        "w/o ECA": _runs([51.0, 53.0, 58.0]),  # mean 54, sd sqrt(13): +2 within 2 + sqrt(13)
        "dilated kernels": _runs([60.0, 70.0]),  # two seeds: no verdict
    }
    s = accuracy.summarise(runs)
    ref = s["TransLoc3D"]
    assert ref["test_ar_1"]["mean"] == 52.0 and ref["test_ar_1"]["std"] == pytest.approx(2.0)
    assert "diff_to_reference" not in ref
    assert ref["val_ar_1_best"]["mean"] == 57.0 and ref["test_ar_1pct"]["min"] == 51.0
    a = s["w/o ARF"]
    assert a["diff_to_reference"] == pytest.approx(-11.0)
    assert a["spread_to_exceed"] == pytest.approx(3.0) and a["exceeds_spread"] is True
    e = s["w/o ECA"]
    assert e["test_ar_1"]["std"] == pytest.approx(math.sqrt(13))
    assert e["diff_to_reference"] == pytest.approx(2.0)
    assert e["spread_to_exceed"] == pytest.approx(2 + math.sqrt(13))
    assert e["exceeds_spread"] is False
    d = s["dilated kernels"]
    assert d["diff_to_reference"] == pytest.approx(13.0)
    assert d["spread_to_exceed"] is None and d["exceeds_spread"] is None
    assert d["seeds"] == [0, 1]


def test_single_seed_has_no_spread():
    s = accuracy.summarise({"TransLoc3D": _runs([50.0]), "MinkLoc3D": _runs([60.0])})
    assert s["TransLoc3D"]["test_ar_1"]["std"] is None
    assert s["MinkLoc3D"]["exceeds_spread"] is None


def test_variant_folders_are_distinct():
    for study in accuracy.STUDIES.values():
        labels = list(study[3])
        assert len({accuracy.slug(v) for v in labels}) == len(labels)
        assert accuracy.REFERENCE in labels


def test_study_runs_every_job_once_and_writes_its_json(tmp_path, monkeypatch):
    """main() with 2 jobs, the training and evaluation replaced by recorders: every (variant,
    seed) once, the threads share passed to new runs, one JSON with every run and summary."""
    import json
    import threading

    calls, lock = [], threading.Lock()

    def fake_train(recipe, root, run, overrides, seed, device, threads):
        with lock:
            calls.append((run.parent.name, seed, (*overrides, threads)))

    def fake_eval(run, root, dataset, device):
        seed = int(run.name.removeprefix("seed"))
        ar = {"transloc3d": 50.0, "w_o_arf": 40.0}[run.parent.name] + seed
        return {
            "run": str(run),
            "test_ar_1": ar,
            "test_ar_1pct": ar,
            "random_test_ar_1": 10.0,
            "random_test_ar_1pct": 10.0,
            "val_ar_1_initial": 20.0,
            "val_ar_1_best": ar + 1,
            "best_epoch": 1,
            "best_step": 1,
            "seconds": 60.0,
            "model_config": {},
        }

    monkeypatch.setattr(accuracy, "train_run", fake_train)
    monkeypatch.setattr(accuracy, "evaluate_run", fake_eval)
    monkeypatch.setattr(accuracy.os, "cpu_count", lambda: 4)
    out = tmp_path / "study.json"
    argv = ["ablations", "--root", str(tmp_path), "--runs", str(tmp_path / "runs")]
    argv += ["--variants", "TransLoc3D", "w/o ARF", "--seeds", "0", "1", "2", "--jobs", "2"]
    assert accuracy.main([*argv, "--out", str(out)]) == 0
    assert sorted((v, s) for v, s, _ in calls) == [
        (v, s) for v in ("transloc3d", "w_o_arf") for s in (0, 1, 2)
    ]
    assert {o for _, _, o in calls} == {(2,), ("model.arf=false", 2)}
    data = json.loads(out.read_text())
    assert sorted(data["runs"]) == ["TransLoc3D", "w/o ARF"]
    assert sorted(data["runs"]["w/o ARF"]) == ["0", "1", "2"]
    assert data["summary"]["w/o ARF"]["diff_to_reference"] == pytest.approx(-10.0)
    assert data["summary"]["w/o ARF"]["exceeds_spread"] is True  # sds 1 + 1 < 10
    # Another root is refused for the same JSON.
    other = tmp_path / "other"
    other.mkdir()
    argv[2] = str(other)
    with pytest.raises(SystemExit):
        accuracy.main([*argv, "--out", str(out)])


def test_train_run_gives_new_and_resumed_runs_their_threads(tmp_path, monkeypatch):
    """A run started as one of two jobs (threads=1) and resumed by a study with one job gets
    the threads of that study, not the ones in its config; a finished run is kept."""
    import subprocess

    from transloc3d.train import trainer

    commands, progress = [], {}
    monkeypatch.setattr(subprocess, "run", lambda cmd, check: commands.append(cmd[3:]))
    monkeypatch.setattr(trainer, "run_progress", lambda run: progress.get(run.name))
    recipe, root, run = tmp_path / "r.yaml", tmp_path / "data", tmp_path / "seed0"
    accuracy.train_run(recipe, root, run, ["model.arf=false"], 0, "cpu", threads=1)
    assert commands.pop() == [
        "train", "--config", str(recipe), "--root", str(root), "--out", str(run),
        "model.arf=false", "seed=0", "threads=1", "--device", "cpu", "--no-progress",
    ]  # fmt: skip
    progress["seed0"] = trainer.RunProgress(epochs=3, planned=40, converged=False)
    accuracy.train_run(recipe, root, run, ["model.arf=false"], 0, "cpu", threads=2)
    assert commands.pop() == [
        "train", "--resume", str(run), "threads=2", "--device", "cpu", "--no-progress",
    ]  # fmt: skip
    progress["seed0"] = trainer.RunProgress(epochs=40, planned=40, converged=False)
    (run / "best.pt").parent.mkdir(parents=True, exist_ok=True)
    (run / "best.pt").write_bytes(b"")
    accuracy.train_run(recipe, root, run, [], 0, "cpu", threads=2)
    assert commands == []


def test_table_says_the_epochs_and_which_runs_converged():
    def run(epochs=None, converged=False):
        r = {"seconds": 600.0}
        if epochs is not None:
            r |= {"epochs": epochs, "converged": converged}
        return r

    assert report._epochs_note([run(30), run(30)]) == " (30)"
    assert report._epochs_note([run(24, True), run(40), run(30, True)]) == (
        " (24-40; 2 of 3 converged)"
    )
    assert report._epochs_note([run(26, True)]) == " (26; converged)"
    assert report._epochs_note([run(30), run()]) == ""  # a row from before epochs were kept
    runs = {"TransLoc3D": _runs([50.0, 52.0, 54.0]), "MinkLoc3D": _runs([60.0])}
    for seeds in runs.values():
        for seed, r in seeds.items():
            r |= run(40 - int(seed), converged=seed == "1")
    payload = {
        "environment": {
            "command": "python benchmarks/accuracy.py full",
            "torch": "2",
            "device": "cpu",
        },
        "dataset": {"root": "d", "test_set": "synthetic"},
        "recipe": "r.yaml",
        "reference": "TransLoc3D",
        "variants": {"TransLoc3D": [], "MinkLoc3D": ["model=minkloc3d"]},
        "runs": runs,
        "summary": accuracy.summarise(runs),
    }
    rows = report.accuracy_table(payload).splitlines()
    assert rows[4].startswith("| TransLoc3D | — | 3 | 52.0 ± 2.0 (50.0-54.0) |")
    assert rows[4].endswith("| 10.0 (38-40; 1 of 3 converged) |")
    assert rows[5].endswith("| 10.0 (40) |")
