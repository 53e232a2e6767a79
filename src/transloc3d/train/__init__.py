"""Training: the paper's recipe (sampler, miner, loss, schedule), the loop and its parts
(callbacks, log, checkpoints, validation), the run folder, DDP and multi-staged
backpropagation. The names below load lazily (the trainer imports torch), so that importing
the package stays cheap."""

from __future__ import annotations

from transloc3d.utils.lazy import lazy_exports

_EXPORTS = {
    "Callback": "transloc3d.train.callbacks",
    "TrainConfig": "transloc3d.train.config",
    "config_from_mapping": "transloc3d.train.config",
    "load_train_config": "transloc3d.train.config",
    "RunLog": "transloc3d.train.log",
    "read_run_log": "transloc3d.train.log",
    "RunProgress": "transloc3d.train.run_folder",
    "TrainState": "transloc3d.train.run_folder",
    "resume_config": "transloc3d.train.run_folder",
    "run_progress": "transloc3d.train.run_folder",
    "TrainSummary": "transloc3d.train.trainer",
    "Trainer": "transloc3d.train.trainer",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
