"""`transloc3d train`: one process, or one of several under torchrun."""

from __future__ import annotations

import argparse
from pathlib import Path

from transloc3d.errors import InputError


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
    p = subparsers.add_parser(
        "train",
        help="train a model with the paper's recipe (one CPU, GPU, or torchrun for several)",
        description="Train a place-recognition model. The run folder gets config.yaml, "
        "log.jsonl, init.pt, last.pt and best.pt (and TensorBoard events when tensorboard is "
        "installed). Several GPUs or processes: torchrun --nproc_per_node=K -m transloc3d train "
        "...; several nodes: add torchrun's --nnodes, --node_rank and --rdzv_endpoint.",
        epilog="Overrides are dotted keys of the config, e.g. optim.lr=1e-4 "
        "sampler.batch_size=64 'schedule.milestones=[40,60]'.",
    )
    p.add_argument(
        "--config", help="training config: a shipped one by name (synthetic_tiny, ...) or a YAML"
    )
    p.add_argument("--out", type=Path, help="run folder to create")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--root", help="dataset root (overrides data.root)")
    p.add_argument("--max-steps", type=int, help="stop after N steps in all, with a checkpoint")
    p.add_argument("--device", help="cpu, cuda or cuda:N (overrides device)")
    p.add_argument("--amp", choices=("bf16", "fp16"), help="mixed precision on CUDA")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from transloc3d.train.config import load_train_config
    from transloc3d.train.run_folder import resume_config
    from transloc3d.train.trainer import Trainer

    extra = list(args.overrides)
    if args.device:
        extra.append(f"device={args.device}")
    if args.amp:
        extra.append(f"amp={args.amp}")
    if args.resume is not None:
        if args.config is not None or args.out is not None:
            raise InputError("--resume RUN_DIR takes the config and folder of that run")
        cfg = resume_config(args.resume)
        if extra or args.root:
            if args.root:
                extra.append(f"data.root={args.root}")
            cfg = cfg.replace(extra)
        out, resume = args.resume, True
    else:
        if args.config is None or args.out is None:
            raise InputError("train needs --config FILE and --out RUN_DIR (or --resume RUN_DIR)")
        cfg = load_train_config(args.config, extra, root=args.root)
        out, resume = args.out, False
    trainer = Trainer(
        cfg, out, resume=resume, max_steps=args.max_steps, progress=not args.no_progress
    )
    summary = trainer.fit()
    if trainer.dist.is_main:
        _report(summary)
    from transloc3d.train.distributed import shutdown_distributed

    shutdown_distributed()
    return 0


def _report(s) -> None:
    def fmt(v):
        return "-" if v is None else f"{v:.1f}"

    if s.converged:
        state = "converged (validation.patience validations without a new best)"
    else:
        state = "finished" if s.finished else "stopped (resume with --resume)"
    if s.new_steps == 0 and s.steps > 0:
        print(
            f"{s.out_dir}: nothing to do: {state} at step {s.steps}, epoch {s.epochs}; the run "
            "folder is unchanged"
        )
        return
    print(f"{s.out_dir}: {state} after {s.steps} steps, {s.epochs} epochs")
    if s.initial_validation:
        iv = s.initial_validation
        print(f"  validation before training: AR@1 {fmt(iv['ar_1'])}  AR@1% {fmt(iv['ar_1pct'])}")
    if s.last_validation:
        lv = s.last_validation
        print(f"  validation, last epoch:     AR@1 {fmt(lv['ar_1'])}  AR@1% {fmt(lv['ar_1pct'])}")
    if s.best_metric is not None:
        print(f"  best.pt: epoch {s.best_epoch}, {fmt(s.best_metric)}")
