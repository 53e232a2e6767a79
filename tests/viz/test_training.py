"""Training-curve picture (`transloc3d show training`): PNG size, one colour per run, refusals."""

from __future__ import annotations

import json

import pytest

from tests.viz.helpers import count_colour, hex_rgb, png_size, read_rgb
from transloc3d.cli import main
from transloc3d.cli.show import run_labels
from transloc3d.train.log import read_run_log
from transloc3d.viz.training import lr_changes, plot_training_curves

EXPECTED = (1100, 450)  # FIGSIZE (11 x 4.5 in) at 100 dpi


def write_log(run, losses, validations, lrs=None, converged=False):
    """A log.jsonl as the trainer writes it: the initial validation, then one line per epoch
    (``validations[e]`` for epoch e, None where it did not validate)."""
    run.mkdir(parents=True)
    lines = [
        {
            "type": "validation",
            "epoch": 0,
            "step": 0,
            "initial": True,
            "validation": {"ar_1": validations[0], "ar_1pct": validations[0]},
        }
    ]
    for e, loss in enumerate(losses, 1):
        rec = {
            "type": "epoch",
            "epoch": e,
            "step": 3 * e,
            "loss": loss,
            "active_share": 0.5,
            "batch_size": 8,
            "next_batch_size": 8,
            "lr": (lrs or [1e-3] * len(losses))[e - 1],
            "seconds": 2.0,
        }
        v = validations[e]
        rec["validation"] = None if v is None else {"ar_1": v, "ar_1pct": v}
        if converged and e == len(losses):
            rec["converged"] = True
        lines.append(rec)
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return run


@pytest.fixture
def runs(tmp_path):
    a = write_log(
        tmp_path / "tl" / "seed0",
        [3.0, 2.0, 1.0, 0.8],
        [20.0, 40.0, None, 60.0, 55.0],
        lrs=[1e-3, 1e-3, 1e-4, 1e-4],
        converged=True,
    )
    b = write_log(tmp_path / "mk" / "seed0", [2.0, 1.0, 0.5, 0.4], [25.0, 50.0, 70.0, 65.0, 70.0])
    return a, b


def test_reader_on_hand_written_logs(runs):
    a, b = (read_run_log(r) for r in runs)
    assert a.validations() == [(0, 20.0), (1, 40.0), (3, 60.0), (4, 55.0)]
    assert a.best() == (3, 60.0) and b.best() == (2, 70.0)  # first one of a tie
    assert lr_changes(a) == [3] and lr_changes(b) == []  # the lines give the rate after
    assert a.seconds == 8.0 and a.epochs[-1].converged and not b.epochs[-1].converged


def test_training_curves_png_size_and_one_colour_per_run(runs, tmp_path):
    logs = {"TransLoc3D": read_run_log(runs[0]), "MinkLoc3D": read_run_log(runs[1])}
    out = plot_training_curves(logs, tmp_path / "pics" / "training.png", title="t")
    assert out == tmp_path / "pics" / "training.png" and png_size(out) == EXPECTED
    px = read_rgb(out)
    assert count_colour(px, hex_rgb("C0")) > 300 and count_colour(px, hex_rgb("C1")) > 300
    assert count_colour(px, hex_rgb("C2")) == 0
    one = plot_training_curves({"MinkLoc3D": logs["MinkLoc3D"]}, tmp_path / "one.png")
    assert count_colour(read_rgb(one), hex_rgb("C1")) == 0
    assert not list(out.parent.glob(".*.tmp")), "temporary file left behind"


def test_training_curves_refusals(runs, tmp_path):
    log = read_run_log(runs[0])
    with pytest.raises(ValueError, match="non-empty dict"):
        plot_training_curves({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="metric 'recall'"):
        plot_training_curves({"a": log}, tmp_path / "x.png", metric="recall")
    with pytest.raises(ValueError, match=r"expected a \.png"):
        plot_training_curves({"a": log}, tmp_path / "x.jpg")
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "log.jsonl").write_text('{"type": "step", "step": 1}\n')
    with pytest.raises(ValueError, match=r"'new': .*fresh/log.jsonl has no finished epoch"):
        plot_training_curves({"new": read_run_log(fresh)}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_run_labels_tell_runs_apart(tmp_path):
    assert run_labels([str(tmp_path / "a"), str(tmp_path / "b")]) == ["a", "b"]
    assert run_labels([str(tmp_path / "tl/seed0"), str(tmp_path / "mk/seed0")]) == [
        "tl/seed0",
        "mk/seed0",
    ]


def test_cli_show_training(runs, tmp_path, capsys):
    out = tmp_path / "t.png"
    assert main(["show", "training", *map(str, runs), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tl/seed0: 4 epochs, best 60.0 after epoch 3" in text
    assert "mk/seed0: 4 epochs, best 70.0 after epoch 2" in text and png_size(out) == EXPECTED
    argv = ["show", "training", str(runs[0]), "--labels", "a", "b", "--out", str(out)]
    assert main(argv) == 2
    assert "--labels: 2 labels for 1 runs" in capsys.readouterr().err
    assert main(["show", "training", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "none/log.jsonl: no training log" in capsys.readouterr().err
