"""The hooks of the training loop: what :meth:`Trainer.fit` tells the parts that watch it.

The log (:class:`transloc3d.train.log.JsonlLog`), TensorBoard and the progress bar
(:mod:`transloc3d.train.monitors`) and the checkpoints
(:class:`transloc3d.train.checkpoints.Checkpoints`) are callbacks: subclasses of
:class:`Callback` that override the hooks they need. ``fit`` calls every callback's hook in
list order (``Trainer(..., callbacks=[...])``), at these points of a run:

    on_fit_start(trainer)                   first; a resumed run has ``trainer.resumed_from``
    on_initial_validation(trainer, record)  a new run that validates: the validation line of
                                            the initial weights
    on_train_start(trainer)                 before the first epoch (new and resumed runs)
    on_epoch_start(trainer, batches)        the epoch's batches (arrays of submap indices);
                                            a resumed epoch starts at ``state.batch_in_epoch``
    on_step_end(trainer, record)            after each step, with its StepRecord; the
                                            trainer's ``state`` counts the step already
    on_epoch_end(trainer, end)              after an epoch's steps: an :class:`EpochEnd`, or
                                            None when the run stopped within the epoch
    on_fit_end(trainer)                     last, also when ``fit`` raises

A callback reads the trainer (``cfg``, ``state``, ``net``, ``out``, ``stopping``, ...) and
changes nothing of it, so callbacks can be left out or replaced one by one without changing
the steps a run computes. This module imports neither torch nor the models.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from transloc3d.train.log import StepRecord
    from transloc3d.train.trainer import Trainer


@dataclass(frozen=True)
class EpochEnd:
    """What the end of an epoch hands the callbacks."""

    #: The epoch line of log.jsonl, with its fields in the line's order.
    record: dict
    #: The epoch's validation (a RecallResult dict); None when the epoch did not validate.
    validation: dict | None
    #: The weights are now best.pt's: a new best validation, or validation is off.
    best: bool


class Callback:
    """A part of the training loop that watches it; every hook does nothing by default.
    ``writes_run_folder``: whether it writes into the run folder (the trainer then holds the
    folder's lock, :class:`~transloc3d.train.run_folder.RunLock`, while it trains)."""

    writes_run_folder = False

    def on_fit_start(self, trainer: Trainer) -> None:
        """Called first in ``fit``, before any step or validation."""

    def on_initial_validation(self, trainer: Trainer, record: dict) -> None:
        """A new run's validation of its initial weights: ``record`` is its log line."""

    def on_train_start(self, trainer: Trainer) -> None:
        """Called once before the first epoch (after the initial validation, if any)."""

    def on_epoch_start(self, trainer: Trainer, batches: list[np.ndarray]) -> None:
        """An epoch starts (or resumes at ``trainer.state.batch_in_epoch``) with ``batches``."""

    def on_step_end(self, trainer: Trainer, record: StepRecord) -> None:
        """A step ended; ``trainer.state`` has counted it, ``trainer.stopping`` says whether
        it is the run's last (``max_steps`` reached)."""

    def on_epoch_end(self, trainer: Trainer, end: EpochEnd | None) -> None:
        """The epoch's steps are over: ``end`` when the epoch was completed (its state
        bookkeeping and validation done), None when the run stopped within it."""

    def on_fit_end(self, trainer: Trainer) -> None:
        """Called last in ``fit``, also when it raises."""
