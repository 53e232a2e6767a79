"""What a person watches while a run trains: the progress bar and TensorBoard (callbacks).

Neither writes anything a resumed run reads; leaving them out changes no step, log line or
checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transloc3d.train.callbacks import Callback, EpochEnd
from transloc3d.train.log import StepRecord


class ProgressBar(Callback):
    """A tqdm bar per epoch with the last step's loss, share of active triplets, batch size and
    clouds/s, and the time left: the mean total of the last ``window`` steps times the steps
    left in the run at the current batch count."""

    def __init__(self, window: int = 20):
        self.window = window
        self.bar = None
        self.step_times: list[float] = []
        self.batches = 0

    def on_fit_start(self, trainer) -> None:
        """Forget the step times of an earlier ``fit``."""
        self.step_times = []

    def on_epoch_start(self, trainer, batches) -> None:
        """Open the epoch's bar, at the batch a resumed epoch starts from."""
        from tqdm import tqdm

        st, epochs = trainer.state, trainer.cfg.schedule.epochs
        self.batches = len(batches)
        self.bar = tqdm(
            total=self.batches,
            initial=st.batch_in_epoch,
            desc=f"epoch {st.epoch + 1}/{epochs}",
            unit="batch",
            dynamic_ncols=True,
        )

    def on_step_end(self, trainer, record: StepRecord) -> None:
        """Advance the bar by one batch and show the step's figures; the epoch's last step (or
        the run's) closes it, before the epoch's validation shows bars of its own."""
        st, epochs = trainer.state, trainer.cfg.schedule.epochs
        self.step_times.append(record.times["total"])
        mean = float(np.mean(self.step_times[-self.window :]))
        left = (self.batches - st.batch_in_epoch) + (epochs - st.epoch - 1) * self.batches
        self.bar.set_postfix(
            loss=f"{record.loss:.3f}",
            active=f"{record.active_share:.0%}",
            bs=record.batch_size,
            clouds_s=f"{record.batch_size / record.times['total']:.1f}",
            eta=f"{left * mean / 60:.1f}min",
        )
        self.bar.update(1)
        if trainer.stopping or st.batch_in_epoch >= self.batches:
            self._close()

    def on_fit_end(self, trainer) -> None:
        """Close a bar left open by an error."""
        self._close()

    def _close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class TensorBoard(Callback):
    """Scalars into TensorBoard event files under ``log_dir``, when
    ``torch.utils.tensorboard`` imports (the ``tensorboard`` package); otherwise nothing.

    Per step ``train/loss``, ``train/active_share``, ``train/batch_size``, ``train/lr``; per
    epoch ``epoch/loss``, ``epoch/active_share`` and, when it validated, ``val/ar_1`` and
    ``val/ar_1pct``; every scalar at the run's step count. A resumed run purges the events
    after its checkpoint's step.
    """

    writes_run_folder = True

    def __init__(self, log_dir: str | Path):
        self.log_dir = Path(log_dir)
        self.writer = None

    def on_fit_start(self, trainer) -> None:
        """Open the writer (events after ``trainer.state.step`` are purged)."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.writer = SummaryWriter(str(self.log_dir), purge_step=trainer.state.step + 1)

    def add(self, tag_values: dict, step: int) -> None:
        """Add every ``tag: value`` whose value is not None at ``step``."""
        if self.writer is not None:
            for tag, value in tag_values.items():
                if value is not None:
                    self.writer.add_scalar(tag, value, step)

    def on_step_end(self, trainer, record: StepRecord) -> None:
        """The step's scalars."""
        scalars = {
            "train/loss": record.loss,
            "train/active_share": record.active_share,
            "train/batch_size": record.batch_size,
            "train/lr": record.lr,
        }
        self.add(scalars, trainer.state.step)

    def on_epoch_end(self, trainer, end: EpochEnd | None) -> None:
        """The epoch's scalars (and its validation's)."""
        if end is None:
            return
        rec, step = end.record, trainer.state.step
        if rec.get("validation"):
            self.add({f"val/{k}": rec["validation"][k] for k in ("ar_1", "ar_1pct")}, step)
        self.add({"epoch/loss": rec["loss"], "epoch/active_share": rec["active_share"]}, step)

    def on_fit_end(self, trainer) -> None:
        """Close the writer."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None
