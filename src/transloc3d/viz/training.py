"""Training curves of one or several runs in one picture: the loss and the validation per epoch.

Drawn from each run's ``log.jsonl`` (:func:`transloc3d.train.log.read_run_log`), so it works on
a run that is still training as well as on a finished one. Left: the mean triplet loss of each
epoch. Right: validation AR@1 (or AR@1%) after each validating epoch, the initial weights' at
epoch 0, the best one (the weights ``best.pt`` holds) marked by a star, a run that early stopping
ended marked by a cross at its last validation. Dotted verticals mark the epochs after which the
learning rate changed (in the run's colour). The picture is 1100 x 450 pixels.
"""

from __future__ import annotations

import os
from pathlib import Path

from transloc3d.errors import InputError
from transloc3d.train.log import RunLog
from transloc3d.viz.figure import check_labels, line_style, new_figure, save_png

FIGSIZE = (11.0, 4.5)
METRICS = {"ar_1": "AR@1", "ar_1pct": "AR@1%"}


def lr_changes(log: RunLog) -> list[int]:
    """Epochs after which the learning rate changed (an epoch line logs the rate after the
    scheduler's step, that is the one the next epoch uses)."""
    out, last = [], log.first_lr
    for e in log.epochs:
        if e.lr is not None and last is not None and e.lr != last:
            out.append(e.epoch)
        if e.lr is not None:
            last = e.lr
    return out


def plot_training_curves(
    runs: dict[str, RunLog],
    path: str | os.PathLike,
    metric: str = "ar_1",
    title: str | None = None,
) -> Path:
    """Draw label -> :class:`RunLog` as loss and validation curves into the PNG ``path``.

    Every run must have at least one finished epoch; ``metric`` is ``ar_1`` or ``ar_1pct``.
    Returns the path written.
    """
    check_labels(runs, "training curves")
    if metric not in METRICS:
        raise InputError(f"metric {metric!r}: expected one of {', '.join(METRICS)}")
    for label, log in runs.items():
        if not log.epochs:
            raise InputError(f"{label!r}: {log.path} has no finished epoch yet")

    fig = new_figure(*FIGSIZE)
    loss_ax, val_ax = fig.subplots(1, 2)
    for i, (label, log) in enumerate(runs.items()):
        style = line_style(i)
        colour = style["color"]
        every = max(1, len(log.epochs) // 12)
        losses = [(e.epoch, e.loss) for e in log.epochs if e.loss is not None]
        if losses:
            loss_ax.plot(
                *zip(*losses, strict=True), lw=1.8, ms=4, markevery=every, label=label, **style
            )
        vals = log.validations(metric)
        best = log.best(metric)
        name = label if best is None else f"{label} (best {best[1]:.1f} @ {best[0]})"
        if vals:
            val_ax.plot(*zip(*vals, strict=True), lw=1.8, ms=4, label=name, **style)
        if best is not None:
            val_ax.plot(*best, marker="*", ms=14, color=colour, mec="black", ls="none")
        if log.epochs[-1].converged and vals:
            val_ax.plot(*vals[-1], marker="X", ms=10, color=colour, mec="black", ls="none")
        for epoch in lr_changes(log):
            for ax in (loss_ax, val_ax):
                ax.axvline(epoch, color=colour, ls=":", lw=1.0, alpha=0.7)
    loss_ax.set_xlabel("epoch")
    loss_ax.set_ylabel("mean triplet loss of the epoch")
    loss_ax.set_title("Training loss (dotted: learning-rate change)")
    val_ax.set_xlabel("epoch (0: initial weights)")
    val_ax.set_ylabel(f"validation {METRICS[metric]} (%)")
    val_ax.set_title(f"Validation {METRICS[metric]} (star: best.pt; X: early stop)")

    for ax in (loss_ax, val_ax):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=9, framealpha=0.9)
    if title:
        fig.suptitle(title)
    return save_png(fig, path)
