"""`transloc3d eval` and `loop-closure`: the benchmark protocol and loop closure.

Top-level imports stay light so that `transloc3d --help` is fast; the work is imported inside
the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from transloc3d.errors import InputError


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
    e = subparsers.add_parser(
        "eval",
        help="AR@1, AR@1%% and Recall@N of checkpoints under the benchmark protocol",
        description="Evaluate checkpoints on the test sets under ROOT (the PointNetVLAD "
        "protocol): every ordered pair of different runs, Recall@1..25 and AR@1% averaged "
        "over the pairs. Prints a table (rows: checkpoints; columns: test sets), optionally "
        "writes the metrics as JSON and one Recall@N plot comparing the checkpoints. "
        "Descriptors are cached per "
        "(checkpoint hash, test set key) under ROOT/.transloc3d_cache/descriptors/.",
    )
    e.add_argument("--checkpoint", required=True, nargs="+", type=Path, metavar="CKPT")
    e.add_argument("--root", required=True, type=Path, help="benchmark root folder")
    e.add_argument(
        "--dataset",
        nargs="+",
        metavar="NAME",
        help="test sets: oxford, university, residential, business, synthetic, or a "
        "protocol.json test set (default: every test set under ROOT)",
    )
    e.add_argument("--json", type=Path, metavar="FILE", help="write the metrics here")
    e.add_argument("--plot", type=Path, metavar="PNG", help="write the Recall@N plot here")
    e.add_argument("--batch-size", type=int, default=16)
    e.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    e.add_argument("--no-cache", action="store_true", help="neither read nor write descriptors")
    e.add_argument("--cache-dir", type=Path, help="cache folder (default ROOT/.transloc3d_cache)")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_eval)

    lc = subparsers.add_parser(
        "loop-closure",
        help="loop-closure precision-recall on a sequence (LoGG3D-Net / OverlapTransformer)",
        description="Each scan of a sequence prepared by `prepare-sequence` is matched (top-1, "
        "Euclidean descriptor distance) against the scans at least --time-window s older; a "
        "match within --revisit m is a true loop, beyond --not-revisit m a false one (the band "
        "between is left out). The descriptor-distance threshold is swept over every distinct "
        "top-1 distance; prints F1-max and the recall at 100%% precision. The submaps' frame is "
        "the sequence's (prepare-sequence --frame; sensor, the peers' protocol, by default) and "
        "is stated in the output. --save-threshold stores the F1-max threshold in a place "
        "index of the same checkpoint and preprocessing, so that its queries are marked known "
        "or unknown places.",
    )
    lc.add_argument("--checkpoint", required=True, type=Path, metavar="CKPT")
    lc.add_argument(
        "--sequence",
        required=True,
        type=Path,
        metavar="DIR",
        help="a prepared run folder (OUT/<dataset>/<run>) or a dataset folder with one run",
    )
    lc.add_argument("--time-window", type=float, default=30.0, help="seconds (default 30)")
    lc.add_argument("--revisit", type=float, default=3.0, help="true loop within, m (default 3)")
    lc.add_argument(
        "--not-revisit", type=float, default=20.0, help="false loop beyond, m (default 20)"
    )
    lc.add_argument("--json", type=Path, metavar="FILE", help="write the curve and matches here")
    lc.add_argument("--plot", type=Path, metavar="PNG", help="write the precision-recall curve")
    lc.add_argument(
        "--save-threshold",
        type=Path,
        metavar="INDEX",
        help="store the F1-max descriptor distance as this index's match threshold",
    )
    lc.add_argument("--batch-size", type=int, default=16)
    lc.add_argument("--device", default="cpu")
    lc.add_argument("--quiet", action="store_true", help="no progress bar")
    lc.set_defaults(func=_cmd_loop_closure)


def _write_json(path: Path, doc: dict) -> None:
    from transloc3d.utils.io import atomic_write_text

    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")


def _cmd_eval(args: argparse.Namespace) -> int:
    from transloc3d.eval.evaluate import evaluate_checkpoints

    result = evaluate_checkpoints(
        args.checkpoint,
        args.root,
        args.dataset,
        batch_size=args.batch_size,
        device=args.device,
        progress=not args.quiet,
        use_cache=not args.no_cache,
        cache_dir=args.cache_dir,
    )
    print(result.table())
    for ck in result.checkpoints:
        for name, d in ck.datasets.items():
            source = (
                "read from the cache"
                if d.from_cache
                else f"computed in {d.descriptor_seconds:.1f} s"
            )
            print(
                f"  {Path(ck.checkpoint).name if ck.checkpoint else ck.hash[:12]} / {name}: "
                f"{d.pairs_counted} of {len(d.pairs)} pairs counted, descriptors {source}"
            )
    if args.json:
        _write_json(args.json, result.to_dict())
        print(f"metrics: {args.json}")
    if args.plot:
        curves = result.recall_curves()
        if not curves:
            raise InputError(f"{args.plot}: nothing to plot, no pair counted a query")
        from transloc3d.viz.curves import plot_recall_curves

        title = "Recall @N: " + ", ".join(result.datasets)
        plot_recall_curves(curves, args.plot, title=title)
        print(f"plot: {args.plot}")
    return 0


def _cmd_loop_closure(args: argparse.Namespace) -> int:
    from transloc3d.eval.loops import LoopClosureParams, evaluate_loop_closure

    params = LoopClosureParams(args.time_window, args.revisit, args.not_revisit)
    result = evaluate_loop_closure(
        args.checkpoint,
        args.sequence,
        params,
        batch_size=args.batch_size,
        device=args.device,
        progress=not args.quiet,
    )
    print(result.summary())
    if args.json:
        _write_json(args.json, result.to_dict())
        print(f"results: {args.json}")
    if args.save_threshold:
        from transloc3d.retrieval.threshold import save_loop_closure_threshold

        value = save_loop_closure_threshold(result, args.save_threshold)
        print(f"match threshold {value:.4g} (F1-max) saved in {args.save_threshold}")
    if args.plot and not result.measurable:
        print(f"plot: not written ({args.plot}): nothing to measure", file=sys.stderr)
    elif args.plot:
        from transloc3d.viz.curves import plot_precision_recall

        label = Path(args.checkpoint).name
        mark = {"recall": result.f1_recall, "precision": result.f1_precision, "f1": result.f1_max}
        plot_precision_recall(
            {label: (result.recall, result.precision)},
            args.plot,
            title=f"Loop closure: {Path(result.sequence).name}",
            marks={label: mark},
        )
        print(f"plot: {args.plot}")
    return 0
