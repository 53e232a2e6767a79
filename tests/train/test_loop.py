"""The parts of the training loop: the callbacks' hooks and contract, and the public step."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from transloc3d.models import read_checkpoint
from transloc3d.train.callbacks import Callback
from transloc3d.train.checkpoints import Checkpoints
from transloc3d.train.run_folder import TrainState
from transloc3d.train.trainer import Trainer
from transloc3d.train.validation import Validation

from .conftest import tiny_config


class Recorder(Callback):
    """Every hook call, with what the trainer says at that moment."""

    def __init__(self):
        self.calls = []

    def on_fit_start(self, trainer):
        self.calls.append(("fit_start", trainer.resumed_from))

    def on_initial_validation(self, trainer, record):
        self.calls.append(("initial_validation", record["type"], record["step"]))

    def on_train_start(self, trainer):
        self.calls.append(("train_start", trainer.state.step))

    def on_epoch_start(self, trainer, batches):
        self.calls.append(("epoch_start", trainer.state.epoch, trainer.state.batch_in_epoch))

    def on_step_end(self, trainer, record):
        self.calls.append(("step", record.step, trainer.state.step, trainer.stopping))

    def on_epoch_end(self, trainer, end):
        done = None if end is None else (end.record["epoch"], end.validation is not None)
        self.calls.append(("epoch_end", done))

    def on_fit_end(self, trainer):
        self.calls.append(("fit_end",))


def _fixed_batches(root, **sections):
    """A config whose batch size never grows: every epoch has the same number of batches."""
    sampler = {"batch_size": 8, "batch_size_limit": 8, "batch_expansion_th": 0.0}
    return tiny_config(root, sampler=sampler, **sections)


def _weights(path):
    return read_checkpoint(path).model_state


def test_hooks_are_called_in_the_documented_order(tiny_root, tmp_path, capsys):
    cfg = _fixed_batches(tiny_root)
    run = tmp_path / "run"
    first = Trainer(cfg, run, max_steps=6)  # with the progress bar
    n = len(first.sampler.epoch_batches(0))
    assert n == 4  # the tiny benchmark's 32 training submaps, batches of 8
    rec = Recorder()
    first.callbacks.append(rec)
    first.fit()
    steps = [("step", s, s, s == 6) for s in range(1, 7)]
    assert (
        rec.calls
        == [
            ("fit_start", None),
            ("initial_validation", "validation", 0),
            ("train_start", 0),
            ("epoch_start", 0, 0),
            *steps[:4],
            ("epoch_end", (1, True)),  # validated
            ("epoch_start", 1, 0),
            *steps[4:],
            ("epoch_end", None),  # max_steps stopped the run within the epoch
            ("fit_end",),
        ]
    )
    shown = capsys.readouterr().err
    assert "epoch 1/2" in shown and "epoch 2/2" in shown and "clouds_s" in shown
    again = Recorder()
    Trainer(cfg, run, resume=True, progress=False, callbacks=[again]).fit()
    assert again.calls == [
        ("fit_start", 6),
        ("train_start", 6),
        ("epoch_start", 1, 2),
        ("step", 7, 7, False),
        ("step", 8, 8, False),
        ("epoch_end", (2, True)),
        ("fit_end",),
    ]
    # The resumed run had no default callbacks: its folder is still the first run's.
    assert read_checkpoint(run / "last.pt").step == 6


def test_callbacks_change_no_step(tiny_root, tmp_path):
    """A run without any callback trains the weights of one with the log, TensorBoard and the
    checkpoints, and writes nothing."""
    cfg = _fixed_batches(tiny_root)
    Trainer(cfg, tmp_path / "full", progress=False).fit()
    bare = Trainer(cfg, tmp_path / "bare", progress=False, callbacks=[])
    summary = bare.fit()
    assert not (tmp_path / "bare").exists()
    assert summary.epochs == 2 and summary.finished
    saved = _weights(tmp_path / "full" / "last.pt")
    state = bare.net.state_dict()
    assert saved.keys() == state.keys()
    for k in saved:
        assert torch.equal(saved[k], state[k]), k


def test_public_step_computes_the_steps_of_fit(tiny_root, tmp_path):
    """epoch_batches + load_batches + train_step by hand equal fit's first three steps: the
    same losses as its log, the same weights as its last.pt, the same state."""
    cfg = _fixed_batches(tiny_root, validation={"every_epochs": 0})
    Trainer(cfg, tmp_path / "fit", max_steps=3, progress=False).fit()
    lines = [json.loads(x) for x in (tmp_path / "fit" / "log.jsonl").read_text().splitlines()]
    logged = [r["loss"] for r in lines if r["type"] == "step"]

    trainer = Trainer(cfg, tmp_path / "hand", progress=False, callbacks=[])
    batches = trainer.epoch_batches(0)
    records = []
    for batch, waited in trainer.load_batches(batches, 0):
        assert waited >= 0
        records.append(trainer.train_step(batch, waited))
        if len(records) == 3:
            break
    assert [r.loss for r in records] == logged
    assert [(r.epoch, r.step, r.batch) for r in records] == [(0, 1, 0), (0, 2, 1), (0, 3, 2)]
    st = trainer.state
    assert (st.step, st.batch_in_epoch, st.epoch_steps) == (3, 3, 3)
    assert st.epoch_sums["loss"] == pytest.approx(sum(logged))
    saved = _weights(tmp_path / "fit" / "last.pt")
    for k, v in trainer.net.state_dict().items():
        assert torch.equal(saved[k], v), k
    # ``start`` skips the batches already done.
    rest = [batch.number for batch, _ in trainer.load_batches(batches, 0, start=2)]
    assert rest == list(range(2, len(batches)))
    trainer.close()


def test_a_checkpoint_follows_the_log_lines_of_its_steps(tiny_root, tmp_path, monkeypatch):
    """When last.pt is written, log.jsonl already ends with the line of its step (the epoch's
    line at an epoch's end): a run killed between the two resumes with a complete log."""
    seen = []
    save = Checkpoints.save

    def spy(self, trainer, name, *args, **kwargs):
        if name == "last.pt":
            last = json.loads(trainer.out.joinpath("log.jsonl").read_text().splitlines()[-1])
            at_epoch_end = trainer.state.batch_in_epoch == 0 and trainer.state.step > 0
            seen.append((trainer.state.step, at_epoch_end, last["type"], last["step"]))
        return save(self, trainer, name, *args, **kwargs)

    monkeypatch.setattr(Checkpoints, "save", spy)
    cfg = _fixed_batches(tiny_root, checkpoint={"every_steps": 1})
    Trainer(cfg, tmp_path / "run", progress=False).fit()
    assert seen[0] == (0, False, "validation", 0)  # after the initial validation's line
    expected = [
        (s, s % 4 == 0, "epoch" if s % 4 == 0 else "step", s) for s in range(1, 9)
    ]  # every step within an epoch, and each epoch's end
    assert seen[1:] == expected


def test_validation_schedule_and_patience():
    cfg = tiny_config("data", schedule={"epochs": 8}, validation={"every_epochs": 3, "patience": 2})
    v = Validation(cfg)
    assert [e for e in range(1, 9) if v.due(e)] == [3, 6, 8]  # and after the last epoch
    assert not Validation(cfg.replace(["validation.every_epochs=0"])).due(8)
    # Patience 2: two stale validations end the run, unless the schedule ended it already.
    assert not v.converged(TrainState(epoch=6, stale_validations=1))
    assert v.converged(TrainState(epoch=6, stale_validations=2))
    assert not v.converged(TrainState(epoch=8, stale_validations=2))
    off = Validation(cfg.replace(["validation.patience=0"]))
    assert not off.converged(TrainState(epoch=6, stale_validations=5))


def test_the_log_module_needs_neither_torch_nor_the_models():
    code = (
        "import sys, transloc3d.train.log, transloc3d.train.callbacks; "
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('transloc3d.m')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
