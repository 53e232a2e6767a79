"""The demo end to end on the mini preset, its reuse on a rerun, and its recipe."""

from __future__ import annotations

from pathlib import Path

import yaml

from transloc3d.demo.run import DEMO_RECIPE, run_demo

REPO = Path(__file__).resolve().parents[2]


def test_recipe_is_the_synthetic_tiny_config():
    cfg = yaml.safe_load((REPO / "configs" / "train" / "synthetic_tiny.yaml").read_text())
    for section, value in DEMO_RECIPE.items():
        if isinstance(value, dict):
            for key, v in value.items():
                assert cfg[section][key] == v, f"{section}.{key}"
        else:
            assert cfg[section] == value, section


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
    for row in result.table.values():
        assert 0.0 <= row["ar_1"] <= 100.0
    index = (out / "INDEX.md").read_text()
    for name in result.files:
        assert f"`{name}`" in index
        assert (out / name.rstrip("/")).exists(), name
    for png in ("recall.png", "retrievals_transloc3d.png", "retrievals_minkloc3d.png", "arf.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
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
