"""The optimiser and the learning-rate schedule of a training config."""

from __future__ import annotations

from collections import Counter

import torch

from transloc3d.train.config import OptimConfig, ScheduleConfig


def build_optimizer(params, cfg: OptimConfig) -> torch.optim.Optimizer:
    """Adam, AdamW or SGD (momentum 0.9) over ``params`` with the config's lr and weight
    decay."""
    if cfg.name == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.name == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, weight_decay=cfg.weight_decay, momentum=0.9)


def build_scheduler(
    optim: torch.optim.Optimizer, cfg: ScheduleConfig
) -> torch.optim.lr_scheduler.MultiStepLR:
    """The per-epoch MultiStepLR of the config's milestones and gamma."""
    return torch.optim.lr_scheduler.MultiStepLR(optim, list(cfg.milestones), cfg.gamma)


def follow_schedule(
    sched: torch.optim.lr_scheduler.MultiStepLR,
    optim: torch.optim.Optimizer,
    schedule: ScheduleConfig,
    lr: float,
) -> None:
    """Make a restored scheduler follow ``schedule`` and the base rate ``lr`` of the config.

    A scheduler's state_dict carries its milestones and gamma, so a run resumed with a changed
    ``schedule`` or ``optim.lr`` (one extended to more epochs, say) would silently keep the old
    ones. Here the learning rate is recomputed for the ``sched.last_epoch`` epochs already done,
    multiplied in the order MultiStepLR multiplies, so that it is bit-identical to the restored
    one when nothing changed.
    """
    milestones = Counter(schedule.milestones)
    current = lr
    for m in sorted(milestones):
        if m <= sched.last_epoch:
            current = current * schedule.gamma ** milestones[m]
    sched.milestones = milestones
    sched.gamma = schedule.gamma
    sched.base_lrs = [lr] * len(optim.param_groups)
    for group in optim.param_groups:
        group["initial_lr"], group["lr"] = lr, current
    sched._last_lr = [current] * len(optim.param_groups)
