"""The run's ``log.jsonl``: writing it during training, reading it back typed.

:class:`JsonlLog` writes the log (a callback of the trainer): a line per step, a line per epoch
and the validation line of the initial weights (the fields are listed in docs/training.md).
:func:`read_run_log` is the one reader of it, for the training-curve picture (``transloc3d show
training``) and the studies under ``benchmarks/``. A resumed run's log has no repeated lines
(:class:`JsonlLog` drops the lines after the checkpoint it resumes from), so each step and each
epoch appears once. Importing this module needs neither torch nor the models.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from transloc3d.errors import InputError, MissingFileError
from transloc3d.train.callbacks import Callback, EpochEnd
from transloc3d.utils.io import atomic_write_text

#: The log's file name in a run folder.
LOG_FILE = "log.jsonl"


@dataclass
class StepRecord:
    """What one step logs: its step line (:meth:`to_dict`) without ``type`` and
    ``active_share``, which are derived."""

    #: Epoch (from 0), step (from 1, over the run), batch number in the epoch.
    epoch: int
    step: int
    batch: int
    #: Clouds in the global batch.
    batch_size: int
    loss: float
    #: Triplets mined and those with a non-zero loss.
    triplets: int
    active: int
    #: Mean anchor-positive / anchor-negative descriptor distance of the mined triplets.
    positive_distance: float
    negative_distance: float
    lr: float
    #: Seconds: data, forward, loss, backward, optimizer and their total.
    times: dict

    @property
    def active_share(self) -> float:
        """The share of the mined triplets that are active (0 without triplets)."""
        return self.active / self.triplets if self.triplets else 0.0

    def to_dict(self) -> dict:
        """The step line of log.jsonl (``type`` first, ``active_share`` last)."""
        return {"type": "step", **self.__dict__, "active_share": self.active_share}


class JsonlLog(Callback):
    """Appends the run's lines to ``path`` (rank 0's callback).

    Writes the validation line of the initial weights, every step's line and every completed
    epoch's line, each as soon as it is known, one JSON object per line. A resumed run first
    rewrites the file (atomically) without the lines whose ``step`` is after the checkpoint's:
    those steps are run again, and the log holds each line once.
    """

    writes_run_folder = True

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def write(self, record: dict) -> None:
        """Append ``record`` as one line (an error of the disk names the file)."""
        try:
            with open(self.path, "a") as fh:
                fh.write(json.dumps(record) + "\n")
        except OSError as exc:
            raise OSError(
                exc.errno, f"writing {self.path.name}: {exc.strerror}", str(self.path)
            ) from None

    def on_fit_start(self, trainer) -> None:
        """A new run starts an empty log (one killed before its first last.pt may have left
        lines: that run is gone, its folder holds no run). On a resume, drop the lines after
        step ``trainer.resumed_from`` (and a last line that a crash or a full disk cut short)."""
        if trainer.resumed_from is None and self.path.is_file():
            atomic_write_text(self.path, "")
        if trainer.resumed_from is not None and self.path.is_file():
            keep = []
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a torn line: its step is run again and written whole
                if rec.get("step", 0) <= trainer.resumed_from:
                    keep.append(line)
            atomic_write_text(self.path, "".join(k + "\n" for k in keep))

    def on_initial_validation(self, trainer, record: dict) -> None:
        """Write the initial validation's line."""
        self.write(record)

    def on_step_end(self, trainer, record: StepRecord) -> None:
        """Write the step's line."""
        self.write(record.to_dict())

    def on_epoch_end(self, trainer, end: EpochEnd | None) -> None:
        """Write the epoch's line (nothing for an epoch the run stopped in)."""
        if end is not None:
            self.write(end.record)


@dataclass(frozen=True)
class EpochEntry:
    """One epoch line: ``epoch`` counts the epochs done (1 after the first)."""

    epoch: int
    step: int
    loss: float | None
    active_share: float | None
    batch_size: int | None
    lr: float | None
    seconds: float
    #: AR@1 and AR@1% (percent) of the validation at the end of this epoch, if it validated.
    validation: dict | None = None
    #: ``validation.patience`` ended the run here.
    converged: bool = False


@dataclass
class RunLog:
    """A run's log: the validation of the initial weights and one entry per finished epoch."""

    path: Path
    epochs: list[EpochEntry] = field(default_factory=list)
    initial_validation: dict | None = None
    steps: int = 0
    #: The learning rate of the first step (the epoch lines give the rate after each epoch).
    first_lr: float | None = None

    @property
    def seconds(self) -> float:
        """Wall seconds of the logged epochs (resumed parts included, pauses between not)."""
        return sum(e.seconds for e in self.epochs)

    def validations(self, metric: str = "ar_1") -> list[tuple[int, float]]:
        """(epoch, ``metric``) of every validation in order, the initial weights' as epoch 0."""
        out = []
        if self.initial_validation and self.initial_validation.get(metric) is not None:
            out.append((0, float(self.initial_validation[metric])))
        for e in self.epochs:
            if e.validation and e.validation.get(metric) is not None:
                out.append((e.epoch, float(e.validation[metric])))
        return out

    def best(self, metric: str = "ar_1") -> tuple[int, float] | None:
        """(epoch, value) of the best validation after training started (first one on ties),
        the one ``best.pt`` holds; None when no epoch validated."""
        trained = [(e, v) for e, v in self.validations(metric) if e > 0]
        if not trained:
            return None
        return max(trained, key=lambda ev: (ev[1], -ev[0]))


def read_run_log(run_dir: str | os.PathLike) -> RunLog:
    """The :class:`RunLog` of a run folder (or of a ``log.jsonl`` path given directly).

    A missing file raises FileNotFoundError; a line that is not a JSON object, or an epoch line
    without its ``epoch``, raises ValueError naming the file and the line.
    """
    path = Path(run_dir)
    if path.is_dir() or path.suffix != ".jsonl":
        path = path / LOG_FILE
    if not path.is_file():
        raise MissingFileError(f"{path}: no training log (is {path.parent} a run folder?)")
    log = RunLog(path=path)
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}:{number}: not a JSON line ({e.msg})") from None
        if not isinstance(rec, dict):
            raise InputError(f"{path}:{number}: expected a JSON object, got {type(rec).__name__}")
        kind = rec.get("type")
        if kind == "step":
            log.steps = max(log.steps, int(rec.get("step", 0)))
            if rec.get("step") == 1:
                log.first_lr = rec.get("lr")
        elif kind == "validation" and rec.get("initial"):
            log.initial_validation = rec.get("validation")
        elif kind == "epoch":
            if not isinstance(rec.get("epoch"), int):
                raise InputError(f"{path}:{number}: epoch line without an integer 'epoch'")
            log.epochs.append(
                EpochEntry(
                    epoch=rec["epoch"],
                    step=int(rec.get("step", 0)),
                    loss=rec.get("loss"),
                    active_share=rec.get("active_share"),
                    batch_size=rec.get("batch_size"),
                    lr=rec.get("lr"),
                    seconds=float(rec.get("seconds", 0.0)),
                    validation=rec.get("validation"),
                    converged=bool(rec.get("converged", False)),
                )
            )
    return log
