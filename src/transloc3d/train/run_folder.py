"""The run folder: which files a training run writes, what they mean, and the queries on them.

A run folder holds

    config.yaml    the resolved training config, every key (the model inline)
    log.jsonl      one JSON line per step, per epoch and for the validation before training
                   (the format and its reader: :mod:`transloc3d.train.log`)
    init.pt        the weights before the first step, without a training state
    last.pt        the weights and the training state (:func:`training_state`): everything a
                   resumed run needs to continue as if never interrupted
    best.pt        the weights of the best validation (with validation off: the last epoch's),
                   without a training state
    tensorboard/   TensorBoard event files, when the ``tensorboard`` package is installed
    .lock          held by the one process writing the run (:class:`RunLock`)

The checkpoints are :func:`transloc3d.models.checkpoint.save_checkpoint` files (written
atomically) that also carry the run's config, epoch, step and metrics. This module reads a
run's state from its ``last.pt`` (:func:`run_progress`, :func:`resume_config`) without
building a trainer.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml

from transloc3d.errors import InputError, MissingFileError
from transloc3d.models.checkpoint import Checkpoint, CheckpointError, read_checkpoint
from transloc3d.train.config import TrainConfig, config_from_mapping
from transloc3d.utils.io import atomic_write_text

CONFIG_FILE = "config.yaml"
INIT_FILE = "init.pt"
LAST_FILE = "last.pt"
BEST_FILE = "best.pt"
TENSORBOARD_DIR = "tensorboard"
LOCK_FILE = ".lock"
#: The files written atomically, whose interrupted writes leave temporaries behind.
ATOMIC_FILES = (CONFIG_FILE, INIT_FILE, LAST_FILE, BEST_FILE, "log.jsonl")
#: The first line of config.yaml: the SHA-256 of the rest, so that a hand edit shows.
_CONFIG_MARK = "# transloc3d run config; sha256 of what follows: "


class RunLock:
    """One writer per run folder: an exclusive ``flock`` on ``RUN/.lock``, which holds the
    writer's PID. The system drops the lock when its process ends, so a crashed run leaves no
    stale lock. Where ``fcntl`` is missing (Windows) it locks nothing."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_FILE
        self._fh = None

    @property
    def held(self) -> bool:
        return self._fh is not None

    def acquire(self) -> None:
        """Take the lock, or raise InputError naming the process that holds it."""
        try:
            import fcntl
        except ImportError:  # not POSIX
            return
        if self._fh is not None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise InputError(
                f"{self.path.parent}: another process (PID {holder}) is writing this run; a run "
                "folder has one writer: wait for it, or use another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh

    def release(self) -> None:
        """Drop the lock (the file stays, empty of meaning until the next writer)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def write_config(run_dir: str | Path, cfg: TrainConfig) -> None:
    """config.yaml: the resolved config, under a first line holding the SHA-256 of the rest."""
    text = cfg.to_yaml()
    digest = hashlib.sha256(text.encode()).hexdigest()
    atomic_write_text(Path(run_dir) / CONFIG_FILE, f"{_CONFIG_MARK}{digest}\n{text}")


def check_config_unedited(run_dir: str | Path, cfg: TrainConfig) -> None:
    """Refuse to resume a run whose config.yaml was edited by hand (its text no longer
    matches the hash on its first line), naming the keys that differ from ``cfg`` (the config
    of last.pt, which a resume continues with): its edits would be silently ignored."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return
    first, _, rest = path.read_text().partition("\n")
    if not first.startswith(_CONFIG_MARK):
        return  # written before the hash was kept: nothing to compare with
    if first[len(_CONFIG_MARK) :] == hashlib.sha256(rest.encode()).hexdigest():
        return
    try:
        edited = _flatten(yaml.safe_load(rest) or {})
    except yaml.YAMLError:
        edited = {}
    saved = _flatten(cfg.to_dict())
    keys = sorted(k for k in set(edited) | set(saved) if edited.get(k) != saved.get(k))
    shown = ", ".join(f"{k}: {saved.get(k)!r} -> {edited.get(k)!r}" for k in keys[:5])
    raise InputError(
        f"{path}: edited since the run wrote it ({shown or 'not valid YAML'}); a resumed run "
        f"continues with {LAST_FILE}'s config: give changes as overrides (transloc3d train "
        f"--resume {run_dir} key=value), or restore the file"
    )


def _flatten(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items() if isinstance(d, dict) else ():
        if isinstance(v, dict) and k != "model":
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@dataclass
class TrainState:
    """Where a run stands: the counters a resumed run continues from (saved in last.pt)."""

    #: Epochs completed.
    epoch: int = 0
    #: Batches of the current epoch (``epoch``, counted from 0) already done.
    batch_in_epoch: int = 0
    #: Steps completed over the whole run.
    step: int = 0
    #: The batch size of the current epoch (it grows between epochs).
    batch_size: int = 32
    #: The best validation figure so far and the epoch that reached it (None: none yet).
    best_metric: float | None = None
    best_epoch: int | None = None
    #: Validations in a row since the best one (early stopping: see :func:`converged`).
    stale_validations: int = 0
    #: Sums over the current epoch's steps so far: loss, triplets, active triplets.
    epoch_sums: dict = field(default_factory=lambda: {"loss": 0.0, "triplets": 0, "active": 0})
    #: Steps of the current epoch so far (the divisor of ``epoch_sums``).
    epoch_steps: int = 0

    def count_step(self, loss: float, triplets: int, active: int) -> None:
        """Count a step of the current epoch with its loss and (active) triplets."""
        self.step += 1
        self.batch_in_epoch += 1
        self.epoch_sums["loss"] += loss
        self.epoch_sums["triplets"] += triplets
        self.epoch_sums["active"] += active
        self.epoch_steps += 1

    def epoch_means(self) -> tuple[float, float]:
        """The current epoch's mean loss and its share of active triplets (the mean active
        over the mean mined, 0 without triplets); (0, 0) before its first step."""
        steps = max(self.epoch_steps, 1)
        mean_triplets = self.epoch_sums["triplets"] / steps
        active = self.epoch_sums["active"] / steps
        return self.epoch_sums["loss"] / steps, active / mean_triplets if mean_triplets else 0.0

    def next_epoch(self) -> None:
        """Count the current epoch as done: the next starts at its first batch, sums at 0."""
        self.epoch += 1
        self.batch_in_epoch = 0
        self.epoch_sums = {"loss": 0.0, "triplets": 0, "active": 0}
        self.epoch_steps = 0

    def to_dict(self) -> dict:
        """The fields as a plain dict (what last.pt stores)."""
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, saved: dict) -> TrainState:
        """The state of a last.pt's ``train_state["state"]``. The key ``converged``, stored by
        the checkpoints of one earlier version, is ignored: :func:`converged` derives it."""
        return cls(**{k: v for k, v in saved.items() if k != "converged"})


def converged(state: TrainState, cfg: TrainConfig) -> bool:
    """Whether early stopping ended the run: ``validation.patience`` validations in a row
    without a new best, before the schedule's last epoch. Derived from the config rather than
    stored, so that a resume with another patience (or 0) follows that one."""
    patience = cfg.validation.patience
    return (
        bool(patience)
        and state.stale_validations >= patience
        and (state.epoch < cfg.schedule.epochs)
    )


def training_state(optim, sched, scaler, state: TrainState) -> dict:
    """The ``train_state`` of last.pt: the optimiser's, the scheduler's and (when enabled) the
    gradient scaler's state dicts, the :class:`TrainState` and the torch RNG state."""
    return {
        "optimizer": optim.state_dict(),
        "scheduler": sched.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else None,
        "state": state.to_dict(),
        "torch_rng": torch.get_rng_state(),
    }


def restore_training_state(saved: dict, optim, sched, scaler) -> TrainState:
    """Load a :func:`training_state` back into ``optim``, ``sched`` and ``scaler``, set the
    torch RNG, and return the saved :class:`TrainState`."""
    optim.load_state_dict(saved["optimizer"])
    sched.load_state_dict(saved["scheduler"])
    if saved.get("scaler"):
        scaler.load_state_dict(saved["scaler"])
    torch.set_rng_state(saved["torch_rng"])
    return TrainState.from_dict(saved["state"])


def check_run_dir(run_dir: Path, resume: bool) -> None:
    """Refuse a run folder that does not fit: resuming one without last.pt raises
    MissingFileError, starting a new run in one that holds last.pt raises InputError (a run is
    never overwritten)."""
    last = run_dir / LAST_FILE
    if resume:
        if not last.is_file():
            raise MissingFileError(f"{run_dir}: nothing to resume (no {LAST_FILE})")
    elif last.exists():
        raise InputError(
            f"{run_dir}: already holds a run ({LAST_FILE}); use --resume {run_dir} to continue "
            "it or another --out"
        )


@dataclass(frozen=True)
class RunProgress:
    """How far a run folder's training went, by its last.pt."""

    #: Epochs completed, and the epochs its config plans.
    epochs: int
    planned: int
    #: Ended early by ``validation.patience``.
    converged: bool

    def done(self, epochs: int | None = None) -> bool:
        """Trained to the end: converged, or ``epochs`` (default: the planned) completed."""
        return self.converged or self.epochs >= (self.planned if epochs is None else epochs)


def run_progress(run_dir: str | Path) -> RunProgress | None:
    """Where the run in ``run_dir`` stands (None: no last.pt yet). An unreadable last.pt
    raises CheckpointError."""
    last = Path(run_dir) / LAST_FILE
    if not last.is_file():
        return None
    ckpt = read_checkpoint(last)
    cfg = _run_config(ckpt)
    if not ckpt.train_state:
        return RunProgress(ckpt.epoch, cfg.schedule.epochs, False)
    saved = ckpt.train_state["state"]
    state = TrainState(saved["epoch"], stale_validations=saved.get("stale_validations", 0))
    return RunProgress(state.epoch, cfg.schedule.epochs, converged(state, cfg))


def resume_config(run_dir: str | Path) -> TrainConfig:
    """The training config a run folder's last.pt was written with (a missing last.pt raises
    MissingFileError, one without a config CheckpointError); a config.yaml edited by hand is
    refused (:func:`check_config_unedited`)."""
    cfg = _run_config(read_checkpoint(Path(run_dir) / LAST_FILE))
    check_config_unedited(run_dir, cfg)
    return cfg


def _run_config(ckpt: Checkpoint) -> TrainConfig:
    if ckpt.run_config is None:
        raise CheckpointError(f"{ckpt.path}: holds no training config")
    return config_from_mapping(ckpt.run_config, f"training config in {ckpt.path}")
