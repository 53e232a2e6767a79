"""Subcommands of this stage (see transloc3d.cli): index build, index query.

Top-level imports stay light so that `transloc3d --help` is fast; the work is imported inside
the handlers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

CLOUD_SUFFIXES = (".bin", ".pcd", ".ply")


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
    p = subparsers.add_parser(
        "index",
        help="build or query a place database (faiss)",
        description="A place database: descriptors, positions and metadata in one index file.",
    )
    sub = p.add_subparsers(dest="index_command", metavar="ACTION", required=True)

    b = sub.add_parser(
        "build",
        help="embed a benchmark test set or a prepared sequence into an index file",
        description="Embed every database submap of a test set (--root/--dataset) or every "
        "submap of a sequence made by `prepare-sequence` (--sequence) and write one index file "
        "(atomically) holding the descriptors, positions, metadata (run, timestamp, file), the "
        "model's and checkpoint's hashes and the preprocessing of raw query scans.",
    )
    b.add_argument("--checkpoint", required=True, type=Path, metavar="CKPT")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--root", type=Path, help="benchmark root (with --dataset)")
    src.add_argument("--sequence", type=Path, metavar="DIR", help="a prepared sequence run folder")
    b.add_argument("--dataset", help="test set under ROOT (oxford, university, synthetic, ...)")
    b.add_argument("--run", nargs="+", metavar="RUN", help="only these runs of the test set")
    b.add_argument("--out", required=True, type=Path, metavar="INDEX", help="index file to write")
    b.add_argument("--kind", default="flat", choices=("flat", "ivf", "hnsw"))
    b.add_argument("--nlist", type=int, help="ivf: number of lists (default ~4 sqrt(n))")
    b.add_argument("--nprobe", type=int, default=16, help="ivf: lists searched (default 16)")
    b.add_argument("--m", type=int, default=16, help="hnsw: links per node (default 16)")
    b.add_argument("--ef-construction", type=int, default=40, help="hnsw (default 40)")
    b.add_argument("--ef-search", type=int, default=128, help="hnsw (default 128)")
    pre = b.add_argument_group(
        "preprocessing of raw query scans",
        "stored in the index; by default the sequence's sequence.json, else none (then only "
        "prepared submaps can be queried). Any of these sets it (the others at their defaults).",
    )
    pre.add_argument("--crop", type=float, help="half-size of the horizontal box, m (25)")
    pre.add_argument("--ground", type=float, help="ground removal threshold, m (0.3)")
    pre.add_argument("--ground-cell", type=float, help="ground estimate grid, m (2)")
    pre.add_argument("--seed", type=int, help="resampling seed (0)")
    b.add_argument("--batch-size", type=int, default=16)
    b.add_argument("--device", default="cpu")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_build)

    q = sub.add_parser(
        "query",
        help="top-k places of a cloud or of every cloud in a folder",
        description="Embed each cloud (a benchmark .bin submap, a KITTI .bin scan, .pcd, .ply) "
        "and print its k nearest places. Raw scans are prepared with the index's "
        "preprocessing; 4096 x 3 float64 .bin files are taken as prepared submaps.",
    )
    q.add_argument("cloud", type=Path, metavar="CLOUD_OR_FOLDER")
    q.add_argument("--index", required=True, type=Path, metavar="INDEX")
    q.add_argument("--checkpoint", required=True, type=Path, metavar="CKPT")
    q.add_argument("-k", type=int, default=5, help="places per query (default 5)")
    q.add_argument(
        "--format",
        default="auto",
        choices=("auto", "submap", "kitti", "pcd", "ply"),
        help="auto: by suffix; a .bin of exactly 4096 x 3 float64 is a submap, else KITTI",
    )
    q.add_argument("--prepared", action="store_true", help="the clouds are already submaps")
    q.add_argument("--nprobe", type=int, help="ivf: lists searched")
    q.add_argument("--ef-search", type=int, help="hnsw: candidate list size")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=_cmd_query)


def _preprocess_from_args(args):
    from transloc3d.data.preprocess import SubmapPreprocess

    given = {
        k: v
        for k, v in {
            "crop": args.crop,
            "ground": args.ground,
            "ground_cell": args.ground_cell,
            "seed": args.seed,
        }.items()
        if v is not None
    }
    return SubmapPreprocess(**given) if given else None


def _cmd_build(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from transloc3d.eval.descriptors import embed_files
    from transloc3d.models.checkpoint import read_checkpoint
    from transloc3d.retrieval.index import IndexSpec, PlaceIndex

    spec = IndexSpec(
        kind=args.kind,
        nlist=args.nlist,
        nprobe=args.nprobe,
        m=args.m,
        ef_construction=args.ef_construction,
        ef_search=args.ef_search,
    )
    pre = _preprocess_from_args(args)
    ckpt = read_checkpoint(args.checkpoint)
    model = ckpt.build_model(args.device)
    start = time.perf_counter()
    if args.root is not None:
        if not args.dataset:
            raise ValueError("index build: --root needs --dataset (a test set under ROOT)")
        from transloc3d.data.protocol import build_test_sets
        from transloc3d.eval.evaluate import resolve_test_sets, set_descriptors

        name = resolve_test_sets(args.root, [args.dataset])[0]
        sets = build_test_sets(args.root, name)
        runs = list(range(len(sets.run_names)))
        if args.run:
            unknown = sorted(set(args.run) - set(sets.run_names))
            if unknown:
                raise ValueError(
                    f"{args.root}: test set {name!r} has no run {', '.join(unknown)} "
                    f"(runs: {', '.join(sets.run_names)})"
                )
            runs = [sets.run_names.index(r) for r in args.run]
        per_run, _, _ = set_descriptors(
            model, sets, ckpt.hash, batch_size=args.batch_size, progress=not args.quiet
        )
        desc = np.concatenate([per_run[r] for r in runs])
        pos = np.concatenate([sets.db_positions[r] for r in runs])
        metas = [
            {"run": sets.run_names[r], "timestamp": int(Path(f).stem), "file": f}
            for r in runs
            for f in sets.db_files[r]
        ]
        source = f"test set {name!r} of {args.root} ({len(runs)} runs)"
    else:
        if args.dataset or args.run:
            raise ValueError("index build: --dataset and --run go with --root, not --sequence")
        from transloc3d.eval.sequence import load_prepared_sequence

        seq = load_prepared_sequence(args.sequence)
        pre = pre or seq.preprocess
        desc = embed_files(model, seq.root, seq.files, args.batch_size, not args.quiet, "index")
        pos = seq.positions
        metas = [
            {"run": seq.run, "timestamp": int(t), "file": f}
            for t, f in zip(seq.timestamps_us, seq.files, strict=True)
        ]
        source = f"sequence {seq.path}"
    if len(desc) == 0:
        raise ValueError(f"index build: {source} has no submaps")
    embedded = time.perf_counter() - start
    index = PlaceIndex.build(
        desc,
        pos,
        metas,
        model_hash=ckpt.model_hash,
        checkpoint_hash=ckpt.hash,
        spec=spec,
        preprocess=pre,
        model_config=ckpt.model_config.to_dict(),
    )
    index.save(args.out)
    built = time.perf_counter() - start - embedded
    print(
        f"wrote {args.out}: {len(index)} places from {source}, {index.descriptor_size}-d, "
        f"kind {index.spec.kind} {index.spec.params() or ''}".rstrip()
    )
    print(f"  descriptors {embedded:.1f} s, index {built:.2f} s")
    if index.preprocess is None:
        print("  no preprocessing stored: only prepared submaps can be queried")
    else:
        print(f"  raw scans are prepared with {index.preprocess.to_dict()}")
    return 0


def _read_cloud(path: Path, fmt: str):
    """(points, prepared) of one query file."""
    from transloc3d.data.benchmark import BIN_BYTES, read_bin
    from transloc3d.data.sequences import read_kitti_scan, read_pcd, read_ply

    if fmt == "auto":
        suffix = path.suffix.lower()
        if suffix == ".bin":
            fmt = "submap" if path.stat().st_size == BIN_BYTES else "kitti"
        elif suffix in (".pcd", ".ply"):
            fmt = suffix[1:]
        else:
            raise ValueError(f"{path}: unknown cloud format (expected {', '.join(CLOUD_SUFFIXES)})")
    if fmt == "submap":
        return read_bin(path), True
    reader = {"kitti": read_kitti_scan, "pcd": read_pcd, "ply": read_ply}[fmt]
    return reader(path), False


def _query_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"{path}: no {', '.join(CLOUD_SUFFIXES)} clouds")
        return files
    if not path.is_file():
        raise FileNotFoundError(f"{path}: cloud not found")
    return [path]


def _cmd_query(args: argparse.Namespace) -> int:
    from transloc3d.retrieval.index import PlaceIndex, PlaceIndexError
    from transloc3d.retrieval.recognizer import PlaceRecognizer

    index = PlaceIndex.load(args.index)
    if len(index) == 0:
        raise PlaceIndexError(f"{args.index}: the database is empty (0 entries)")
    if args.nprobe is not None or args.ef_search is not None:
        index.set_search_params(nprobe=args.nprobe, ef_search=args.ef_search)
    rec = PlaceRecognizer.from_checkpoint(args.checkpoint, index, device=args.device)
    results = []
    for f in _query_files(args.cloud):
        points, prepared = _read_cloud(f, args.format)
        matches = rec.query(points, args.k, prepared=prepared or args.prepared, name=str(f))
        results.append((f, matches))
    if args.json:
        doc = {
            "index": str(args.index),
            "checkpoint": str(args.checkpoint),
            "k": args.k,
            "queries": [
                {"file": str(f), "matches": [m.to_dict() for m in ms]} for f, ms in results
            ],
        }
        print(json.dumps(doc, indent=2))
        return 0
    for f, ms in results:
        print(f"{f}:")
        rows = [
            (
                m.rank + 1,
                f"{m.distance:.4f}",
                ", ".join(f"{v:.2f}" for v in m.position),
                m.meta.run,
                "" if m.meta.timestamp is None else m.meta.timestamp,
                m.meta.file,
            )
            for m in ms
        ]
        header = ("rank", "distance", "position", "run", "timestamp", "file")
        widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
        for row in (header, *rows):
            print("  " + "  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)))
    return 0
