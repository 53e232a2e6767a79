"""`transloc3d show retrievals | arf | training`: pictures."""

from __future__ import annotations

import argparse
from pathlib import Path

from transloc3d.errors import InputError


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
    show = subparsers.add_parser(
        "show",
        help="pictures of what a model does (PNG)",
        description="Pictures of what a model does, written as PNG files.",
    )
    kinds = show.add_subparsers(dest="picture", metavar="PICTURE")

    ret = kinds.add_parser(
        "retrievals",
        help="queries and their top retrievals, framed green/red by correctness",
        description=(
            "Queries of one (database run, query run) pair of a test set and their nearest "
            "database submaps by descriptor distance, each framed green if it is a true "
            "neighbour of the protocol (<= 25 m) and red otherwise."
        ),
    )
    ret.add_argument("--checkpoint", required=True, help="model checkpoint (.pt)")
    ret.add_argument("--root", required=True, help="benchmark root folder")
    ret.add_argument("--dataset", required=True, help="test set name, e.g. oxford, synthetic")
    ret.add_argument("--queries", type=int, default=4, help="number of queries (rows); default 4")
    ret.add_argument("--top", type=int, default=4, help="retrievals per query; default 4")
    ret.add_argument(
        "--pair",
        nargs=2,
        metavar=("DB_RUN", "QUERY_RUN"),
        help="run names (default: the first pair with a query that has a true neighbour)",
    )
    ret.add_argument("--seed", type=int, default=0, help="seed of the query draw; default 0")
    ret.add_argument("--batch-size", type=int, default=16, help="clouds per forward pass")
    ret.add_argument("--device", default="cpu", help="torch device; default cpu")
    ret.add_argument("--out", required=True, help="PNG file to write")
    ret.set_defaults(func=_cmd_retrievals)

    arf = kinds.add_parser(
        "arf",
        help="TransLoc3D's ARF branch weights per voxel, top and side views",
        description=(
            "The dominant ARF branch (receptive field) at each voxel of each cloud, top view "
            "(x-y) and side view (x-z), and each branch's share of the voxels. Clouds: .bin "
            "submaps given as FILE arguments, or seeded queries of --root/--dataset."
        ),
    )
    arf.add_argument("files", nargs="*", metavar="FILE", help="benchmark .bin submaps")
    arf.add_argument("--checkpoint", required=True, help="TransLoc3D checkpoint with ARF (.pt)")
    arf.add_argument("--root", help="benchmark root folder (instead of FILEs)")
    arf.add_argument("--dataset", help="test set whose queries to draw from (with --root)")
    arf.add_argument(
        "--queries", type=int, default=3, help="clouds drawn from --dataset; default 3"
    )
    arf.add_argument("--seed", type=int, default=0, help="seed of the query draw; default 0")
    arf.add_argument("--device", default="cpu", help="torch device; default cpu")
    arf.add_argument("--out", required=True, help="PNG file to write")
    arf.set_defaults(func=_cmd_arf)

    tr = kinds.add_parser(
        "training",
        help="training loss and validation AR@1 per epoch of one or more runs",
        description=(
            "The mean loss of each epoch and the validation score after each validating epoch "
            "of one or more run folders (from their log.jsonl; a run still training works "
            "too), the best validation (best.pt) starred, learning-rate changes dotted."
        ),
    )
    tr.add_argument("runs", nargs="+", metavar="RUN", help="run folders (holding log.jsonl)")
    tr.add_argument(
        "--labels", nargs="+", metavar="LABEL", help="one legend label per RUN (default: names)"
    )
    tr.add_argument(
        "--metric", choices=("ar_1", "ar_1pct"), default="ar_1", help="validation score drawn"
    )
    tr.add_argument("--title", help="picture title")
    tr.add_argument("--out", required=True, help="PNG file to write")
    tr.set_defaults(func=_cmd_training)

    show.set_defaults(func=lambda args: _no_picture(show))


def _no_picture(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _cmd_retrievals(args: argparse.Namespace) -> int:
    from transloc3d.viz.retrievals import show_retrievals

    out = show_retrievals(
        args.checkpoint,
        args.root,
        args.dataset,
        args.out,
        queries=args.queries,
        pair=args.pair,
        seed=args.seed,
        top=args.top,
        batch_size=args.batch_size,
        device=args.device,
        progress=True,
    )
    print(f"wrote {out}")
    return 0


def _cmd_arf(args: argparse.Namespace) -> int:
    from transloc3d.viz.arf import show_arf

    if args.files and (args.root or args.dataset):
        raise InputError("give FILEs or --root/--dataset, not both")
    if not args.files and not (args.root and args.dataset):
        raise InputError("give .bin FILEs, or --root and --dataset to draw test queries")
    out = show_arf(
        args.checkpoint,
        args.out,
        files=args.files,
        root=args.root,
        dataset=args.dataset,
        queries=args.queries,
        seed=args.seed,
        device=args.device,
    )
    print(f"wrote {out}")
    return 0


def run_labels(runs: list[str]) -> list[str]:
    """Legend labels for run folders: their names, with as many parent folders as it takes to
    tell them apart (``transloc3d/seed0`` and ``minkloc3d/seed0``)."""
    paths = [Path(r).resolve() for r in runs]
    depth = 1
    while True:
        labels = ["/".join(p.parts[-depth:]) for p in paths]
        if len(set(labels)) == len(labels) or depth >= max(len(p.parts) for p in paths):
            return labels
        depth += 1


def _cmd_training(args: argparse.Namespace) -> int:
    from transloc3d.train.log import read_run_log
    from transloc3d.viz.training import plot_training_curves

    labels = args.labels or run_labels(args.runs)
    if len(labels) != len(args.runs):
        raise InputError(f"--labels: {len(labels)} labels for {len(args.runs)} runs")
    if len(set(labels)) != len(labels):
        raise InputError(f"--labels: each run needs its own label, got {labels}")
    logs = {label: read_run_log(run) for label, run in zip(labels, args.runs, strict=True)}
    out = plot_training_curves(logs, args.out, metric=args.metric, title=args.title)
    for label, log in logs.items():
        best = log.best(args.metric)
        at = "no validation yet" if best is None else f"best {best[1]:.1f} after epoch {best[0]}"
        print(f"{label}: {len(log.epochs)} epochs, {at}")
    print(f"wrote {out}")
    return 0
