"""The run folder's config.yaml and checkpoints, written during training (a callback).

What each file holds: :mod:`transloc3d.train.run_folder`. Every checkpoint is written
atomically (a temporary file renamed into place), so a run killed at any moment leaves the
previous version of each file or the new one, never a partial file.
"""

from __future__ import annotations

from pathlib import Path

from transloc3d.models.checkpoint import save_checkpoint
from transloc3d.train.callbacks import Callback, EpochEnd
from transloc3d.train.log import StepRecord
from transloc3d.train.run_folder import (
    BEST_FILE,
    INIT_FILE,
    LAST_FILE,
    training_state,
    write_config,
)


class Checkpoints(Callback):
    """Writes ``run_dir``'s config.yaml, init.pt, last.pt and best.pt (rank 0's callback).

    - on_fit_start: creates the folder and writes config.yaml (a resumed run: the config it
      resumes with); a new run's init.pt.
    - on_train_start: a new run's last.pt, so that a run stopped in its first epoch resumes.
    - on_step_end: last.pt every ``checkpoint.every_steps`` steps and at the run's last step
      (``trainer.stopping``), when the step is not the epoch's last (its end writes that one).
    - on_epoch_end: best.pt when ``end.best``, then last.pt; both with the epoch's validation
      as their ``metrics``, if it validated.

    last.pt holds the training state (:func:`transloc3d.train.run_folder.training_state`);
    init.pt and best.pt hold weights only. Listed after the log among the callbacks, a
    checkpoint is written after the log lines of the steps it holds: a run killed between the
    two resumes with the log of every step it has done.
    """

    writes_run_folder = True

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.batches = 0

    def save(self, trainer, name: str, metrics: dict | None = None, with_state: bool = True):
        """Write checkpoint ``name`` of ``trainer``'s network at its state's epoch and step."""
        st = trainer.state
        state = None
        if with_state:
            state = training_state(trainer.optim, trainer.sched, trainer.scaler, st)
        save_checkpoint(
            self.run_dir / name,
            trainer.net,
            run_config=trainer.cfg.to_dict(),
            epoch=st.epoch,
            step=st.step,
            metrics=metrics or {},
            train_state=state,
        )

    def on_fit_start(self, trainer) -> None:
        """The folder, config.yaml, and a new run's init.pt."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_config(self.run_dir, trainer.cfg)
        if trainer.resumed_from is None:
            self.save(trainer, INIT_FILE, with_state=False)

    def on_train_start(self, trainer) -> None:
        """A new run's first last.pt."""
        if trainer.resumed_from is None:
            self.save(trainer, LAST_FILE)

    def on_epoch_start(self, trainer, batches) -> None:
        """Note the epoch's length."""
        self.batches = len(batches)

    def on_step_end(self, trainer, record: StepRecord) -> None:
        """last.pt within an epoch: every ``checkpoint.every_steps`` steps and at the end."""
        st, every = trainer.state, trainer.cfg.checkpoint.every_steps
        due = trainer.stopping or (every and st.step % every == 0)
        if due and st.batch_in_epoch < self.batches:
            self.save(trainer, LAST_FILE)

    def on_epoch_end(self, trainer, end: EpochEnd | None) -> None:
        """best.pt (when these weights are the best) and last.pt at a completed epoch."""
        if end is None:
            return
        metrics = {"validation": end.validation} if end.validation else {}
        if end.best:
            self.save(trainer, BEST_FILE, metrics, with_state=False)
        self.save(trainer, LAST_FILE, metrics)
