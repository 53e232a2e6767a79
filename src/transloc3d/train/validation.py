"""Validation during training: when a run validates, which validation is the best, and when
``validation.patience`` ends the run (early stopping).

The figures are AR@1 and AR@1% (percent) on the databases and queries of the held-out
training runs (:func:`validate_sets`); ``validation.metric`` chooses the one that decides
best.pt and patience.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from transloc3d.train.config import TrainConfig
from transloc3d.train.run_folder import TrainState, converged

#: The figures of a validation that the log and TensorBoard record.
LOGGED = ("ar_1", "ar_1pct")


def validate_sets(net, root: Path, sets, batch_size: int, progress: bool) -> dict:
    """The RecallResult dict (``ar_1``, ``ar_1pct``, ...) of ``net`` on the validation sets
    ``sets`` (the validation runs' EvalSets), embedding ``batch_size`` clouds at a time; ``net``
    may be left in eval mode."""
    from transloc3d.eval.descriptors import embed_files
    from transloc3d.eval.metrics import evaluate_sets

    descs = [
        embed_files(net, root, files, batch_size, progress=progress, desc=f"validating {run}")
        for run, files in zip(sets.run_names, sets.db_files, strict=True)
    ]
    return evaluate_sets(sets, descs).to_dict()


def logged(result: dict) -> dict:
    """The figures of ``result`` that the log records (:data:`LOGGED`)."""
    return {k: result[k] for k in LOGGED}


class Validation:
    """The validation schedule, the best validation and early stopping of a run's config.

    ``validate`` arguments are callables that validate the current weights and return a
    RecallResult dict (or None). Validation changes the run's :class:`TrainState`
    (``best_metric``, ``best_epoch``, ``stale_validations``): it is part of the loop, not a
    callback.
    """

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.every = cfg.validation.every_epochs
        self.metric = cfg.validation.metric

    @property
    def enabled(self) -> bool:
        """Whether the run validates at all (``validation.every_epochs`` > 0)."""
        return self.every > 0

    def due(self, epoch: int) -> bool:
        """Whether the end of epoch ``epoch`` (epochs done, from 1) validates: every
        ``validation.every_epochs`` epochs and after the schedule's last."""
        return self.enabled and (epoch % self.every == 0 or epoch == self.cfg.schedule.epochs)

    def initial(self, validate: Callable[[], dict | None]) -> tuple[dict | None, dict | None]:
        """A new run's validation of its initial weights: (the result, its log line), or
        (None, None) when the run does not validate."""
        if not self.enabled:
            return None, None
        result = validate()
        record = {
            "type": "validation",
            "epoch": 0,
            "step": 0,
            "initial": True,
            "validation": result and logged(result),
        }
        return result, record

    def end_epoch(
        self, state: TrainState, record: dict, validate: Callable[[], dict | None]
    ) -> tuple[dict | None, bool]:
        """At the end of epoch ``state.epoch`` (counted already), validate if due; returns
        (the result or None, whether it is a new best).

        A validation adds ``validation`` (the :data:`LOGGED` figures) to the epoch's log line
        ``record``, and ``converged: true`` when patience ends the run there. A new best (a
        strictly higher ``validation.metric``) sets ``state.best_metric`` and
        ``state.best_epoch`` and restarts ``state.stale_validations``; any other validation
        adds one to it.
        """
        if not self.due(state.epoch):
            return None, False
        result = validate()
        value = result[self.metric] if result else None
        record["validation"] = logged(result) if result else None
        best = value is not None and (state.best_metric is None or value > state.best_metric)
        if best:
            state.best_metric, state.best_epoch = value, state.epoch
            state.stale_validations = 0
        elif value is not None:
            state.stale_validations += 1
        if self.converged(state):
            record["converged"] = True
        return result, best

    def converged(self, state: TrainState) -> bool:
        """Whether patience has ended the run (:func:`transloc3d.train.run_folder.converged`)."""
        return converged(state, self.cfg)
