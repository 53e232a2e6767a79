"""Reading log.jsonl back (transloc3d.train.log) against what the trainer did and saved."""

from __future__ import annotations

import pytest

from transloc3d.models import read_checkpoint
from transloc3d.train.log import read_run_log
from transloc3d.train.trainer import Trainer
from transloc3d.viz.training import lr_changes

from .conftest import tiny_config


def test_log_of_an_early_stopped_run_matches_the_trainer(tiny_root, tmp_path, monkeypatch):
    # Scripted validations: the best after epoch 2, two without a new best (one a tie), so
    # patience 2 ends the run after epoch 4 of 8.
    scores = iter([10.0, 20.0, 30.0, 25.0, 30.0])
    monkeypatch.setattr(Trainer, "validate", lambda self: {"ar_1": next(scores), "ar_1pct": 1.0})
    cfg = tiny_config(tiny_root, schedule={"epochs": 8}, validation={"patience": 2})
    run = tmp_path / "run"
    summary = Trainer(cfg, run, progress=False).fit()

    log = read_run_log(run)
    assert log.path == run / "log.jsonl" and read_run_log(log.path).epochs == log.epochs
    assert [e.epoch for e in log.epochs] == [1, 2, 3, 4]
    assert log.validations() == [(0, 10.0), (1, 20.0), (2, 30.0), (3, 25.0), (4, 30.0)]
    assert log.validations("ar_1pct")[1:] == [(e, 1.0) for e in range(1, 5)]
    assert log.best() == (2, 30.0) == (read_checkpoint(run / "best.pt").epoch, 30.0)
    assert log.best() == (summary.best_epoch, summary.best_metric)
    assert [e.converged for e in log.epochs] == [False, False, False, True]
    assert log.steps == summary.steps == log.epochs[-1].step
    assert log.seconds > 0 and all(e.loss > 0 for e in log.epochs)
    assert lr_changes(log) == [1]  # milestones [1], gamma 0.5
    assert [e.lr for e in log.epochs] == pytest.approx([5e-4] * 4)


def test_log_of_a_resumed_run_equals_the_uninterrupted_one(tiny_root, tmp_path):
    cfg = tiny_config(tiny_root)
    Trainer(cfg, tmp_path / "whole", progress=False).fit()
    Trainer(cfg, tmp_path / "part", max_steps=3, progress=False).fit()
    Trainer(cfg, tmp_path / "part", resume=True, progress=False).fit()
    whole, part = read_run_log(tmp_path / "whole"), read_run_log(tmp_path / "part")
    assert [(e.epoch, e.step, e.loss, e.validation) for e in part.epochs] == [
        (e.epoch, e.step, e.loss, e.validation) for e in whole.epochs
    ]
    assert part.validations() == whole.validations() and part.steps == whole.steps


def test_bad_logs_name_the_file_and_line(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"run/log.jsonl: no training log"):
        read_run_log(tmp_path / "run")
    log = tmp_path / "log.jsonl"
    log.write_text('{"type": "step", "step": 1}\n{"type": "epoch", "epo\n')
    with pytest.raises(ValueError, match=r"log.jsonl:2: not a JSON line"):
        read_run_log(log)
    log.write_text("[1, 2]\n")
    with pytest.raises(ValueError, match=r"log.jsonl:1: expected a JSON object"):
        read_run_log(log)
    log.write_text('{"type": "epoch", "epoch": "one"}\n')
    with pytest.raises(ValueError, match=r"log.jsonl:1: epoch line without an integer 'epoch'"):
        read_run_log(log)
    log.write_text('{"type": "step", "step": 1, "loss": 1.0}\n\n')
    empty = read_run_log(log)  # a run still in its first epoch
    assert empty.epochs == [] and empty.steps == 1 and empty.best() is None
