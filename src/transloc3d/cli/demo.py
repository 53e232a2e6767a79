"""`transloc3d demo`: the first command."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
    from transloc3d.demo.run import DEMO_EPOCHS  # light: the heavy imports are in run_demo

    p = subparsers.add_parser(
        "demo",
        help="synthetic data -> train TransLoc3D and MinkLoc3D -> evaluate -> table and pictures",
        description="Generate the small synthetic benchmark, train TransLoc3D and the MinkLoc3D "
        "baseline with the same recipe, evaluate both beside their random initial weights, and "
        "write the table, the Recall@N plot, retrieval and ARF pictures under OUT. Rerun after "
        "an interruption: finished steps are reused, an unfinished training resumes.",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder (default out/demo)")
    p.add_argument("--preset", default="small", choices=("mini", "small"), help="synthetic preset")
    p.add_argument(
        "--epochs",
        type=int,
        default=DEMO_EPOCHS,
        help=f"training epochs of both models (default {DEMO_EPOCHS}; the recipe's full "
        "schedule is 30, its learning-rate drop kept in proportion)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from transloc3d.demo.run import run_demo

    result = run_demo(
        args.out,
        preset=args.preset,
        epochs=args.epochs,
        device=args.device,
        progress=not args.no_progress,
    )
    print()
    print("Place recognition on the synthetic test runs (percent, averaged over run pairs):")
    print(result.table_text())
    print()
    print(f"Everything is under {result.out} (what each file is: {result.out / 'INDEX.md'});")
    print(f"took {result.seconds['total']:.0f} s.")
    return 0
