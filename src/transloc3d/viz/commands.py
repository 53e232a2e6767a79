"""Subcommands of this stage (see transloc3d.cli): `transloc3d show retrievals | arf`."""

from __future__ import annotations

import argparse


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
        raise ValueError("give FILEs or --root/--dataset, not both")
    if not args.files and not (args.root and args.dataset):
        raise ValueError("give .bin FILEs, or --root and --dataset to draw test queries")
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
