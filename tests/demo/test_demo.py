"""The demo end to end on the mini preset, its reuse on a rerun, and its recipe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from transloc3d.demo.run import DEMO_EPOCHS, demo_recipe, run_demo, shortened_schedule

REPO = Path(__file__).resolve().parents[2]


def test_shortened_schedule_keeps_the_milestones_in_proportion():
    recipe = {"epochs": 30, "milestones": [20], "gamma": 0.1}
    assert shortened_schedule(recipe, 30) == recipe
    assert shortened_schedule(recipe, 20) == {"epochs": 20, "milestones": [13], "gamma": 0.1}
    # 2/3 of 2 epochs rounds to 1; of 1 epoch the drop would come at the end: none.
    assert shortened_schedule(recipe, 2)["milestones"] == [1]
    assert shortened_schedule(recipe, 1)["milestones"] == []
    # Milestones that meet after rounding become one.
    three = {"epochs": 200, "milestones": [80, 120, 160], "gamma": 0.1}
    assert shortened_schedule(three, 5)["milestones"] == [2, 3, 4]
    assert shortened_schedule(three, 3)["milestones"] == [1, 2]
    with pytest.raises(ValueError, match="at least 1"):
        shortened_schedule(recipe, 0)
    assert DEMO_EPOCHS == 15 and demo_recipe()[0]["schedule"]["epochs"] == 30
    assert shortened_schedule(recipe, DEMO_EPOCHS)["milestones"] == [10]


def test_demo_on_mini_then_rerun_reuses_everything(tmp_path, capsys):
    out = tmp_path / "demo"
    result = run_demo(out, preset="mini", epochs=1, progress=False)
    labels = list(result.table)
    assert labels == [
        "TransLoc3D (trained)",
        "TransLoc3D (random weights)",
        "MinkLoc3D (trained)",
        "MinkLoc3D (random weights)",
    ]
    # Each row is its own checkpoint's AR@1, evaluated here again without the descriptor cache:
    # a row wired to the wrong checkpoint (trained and random swapped) fails.
    from transloc3d.eval import evaluate_checkpoints

    checkpoints = [
        out / "runs" / model / name for model in ("transloc3d", "minkloc3d")
        for name in ("best.pt", "init.pt")
    ]  # fmt: skip
    again = evaluate_checkpoints(checkpoints, out / "data", ["synthetic"], use_cache=False)
    for label, ck in zip(labels, again.checkpoints, strict=True):
        assert result.table[label]["ar_1"] == ck.datasets["synthetic"].ar_1, label
    index = (out / "INDEX.md").read_text()
    for name in result.files:
        assert f"`{name}`" in index
        assert (out / name.rstrip("/")).exists(), name
    pngs = ("recall.png", "training.png", "retrievals_transloc3d.png", "retrievals_minkloc3d.png")
    for png in (*pngs, "arf.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    command = f"transloc3d demo --out {out} --preset mini --epochs 1"
    assert f"Command: `{command}`" in (out / "results.md").read_text()
    saved = json.loads((out / "results.json").read_text())
    assert saved["command"] == command and saved["epochs"] == 1
    first = capsys.readouterr().out
    assert "generating" in first and "training for 1 epochs" in first
    # More epochs: both trainings resume where they stopped; the dataset is reused.
    again = run_demo(out, preset="mini", epochs=2, progress=False)
    text = capsys.readouterr().out
    assert "dataset: reusing" in text
    assert "transloc3d: resuming the unfinished run" in text
    assert "minkloc3d: resuming the unfinished run" in text
    # Once finished, a rerun trains nothing and finds the same numbers.
    third = run_demo(out, preset="mini", epochs=2, progress=False)
    text = capsys.readouterr().out
    assert "transloc3d: reusing the trained run" in text and "minkloc3d: reusing" in text
    assert third.table == again.table
