"""`transloc3d index build` and `index query`: the place database.

Top-level imports stay light so that `transloc3d --help` is fast; the work is imported inside
the handlers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from transloc3d.cli.data import POSE_VALUES, add_pose_source_options
from transloc3d.data.lidar.frames import FRAMES
from transloc3d.errors import InputError, MissingFileError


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
    b.add_argument(
        "--max-distance",
        type=float,
        metavar="D",
        help="match threshold stored in the index: a query whose nearest place is farther (in "
        "descriptor distance) is not a known place",
    )
    pre = b.add_argument_group(
        "preprocessing of raw query scans (with --root)",
        "stored in the index. With --sequence it is the sequence's (sequence.json), frame "
        "included, and cannot be changed; with --root none is stored unless one of these is "
        "given (the others at their defaults), and then only prepared submaps can be queried.",
    )
    pre.add_argument("--crop", type=float, help="half-size of the horizontal box, m (25)")
    pre.add_argument("--ground", type=float, help="ground removal threshold, m (0.3)")
    pre.add_argument("--ground-cell", type=float, help="ground estimate grid, m (2)")
    pre.add_argument("--seed", type=int, help="resampling seed (0)")
    pre.add_argument(
        "--frame",
        choices=FRAMES,
        help="frame convention of the test set's submaps (world: benchmark submaps are in the "
        "world's axes)",
    )
    b.add_argument("--batch-size", type=int, default=16)
    b.add_argument("--device", default="cpu")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_build)

    q = sub.add_parser(
        "query",
        help="top-k places of a cloud, of every cloud in a folder or bag, or of paths on stdin",
        description="Embed each cloud (a benchmark .bin submap, a KITTI .bin scan, .pcd, .ply, "
        "the PointCloud2 scans of a bag) and print its k nearest places. Raw scans are brought "
        "into the index's frame and prepared with its preprocessing; 4096 x 3 float64 .bin "
        "files are taken as prepared submaps. A world-frame index needs each raw scan's pose: "
        "--pose for one cloud, --poses (paired with the scans as prepare-sequence pairs them) "
        "or --odom-topic for many. With a match threshold (the index's, or --max-distance) "
        "each match is marked known or unknown.",
    )
    q.add_argument("cloud", type=Path, metavar="CLOUD_OR_FOLDER", nargs="?")
    q.add_argument("--index", required=True, type=Path, metavar="INDEX")
    q.add_argument("--checkpoint", required=True, type=Path, metavar="CKPT")
    q.add_argument("-k", type=int, default=5, help="places per query (default 5)")
    q.add_argument(
        "--format",
        default="auto",
        choices=("auto", "submap", "kitti", "pcd", "ply", "rosbag"),
        help="auto: by suffix; a .bin of exactly 4096 x 3 float64 is a submap, else KITTI",
    )
    q.add_argument("--prepared", action="store_true", help="the clouds are already submaps")
    q.add_argument(
        "--max-distance",
        type=float,
        metavar="D",
        help="match threshold for this query (default: the index's, if it has one)",
    )
    poses = q.add_argument_group(
        "poses of raw scans (a world-frame index needs them; a sensor-frame one does not)"
    )
    poses.add_argument(
        "--pose", **POSE_VALUES, help="the pose of the one cloud queried (its rotation is used)"
    )
    add_pose_source_options(poses)
    q.add_argument(
        "--stdin",
        action="store_true",
        help="read one cloud path a line from stdin (optionally followed by its pose, x y z qx "
        "qy qz qw) and answer each as it comes, in one process (no start-up per query)",
    )
    q.add_argument("--nprobe", type=int, help="ivf: lists searched")
    q.add_argument("--ef-search", type=int, help="hnsw: candidate list size")
    q.add_argument("--json", action="store_true", help="print JSON (with --stdin: one line each)")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=_cmd_query)


_PREPROCESS_OPTIONS = ("crop", "ground", "ground_cell", "seed", "frame")


def _preprocess_from_args(args):
    """The preprocessing the options give (frame default: world, as benchmark submaps are in
    the world's axes), or None when none is given."""
    from transloc3d.data.lidar.frames import WORLD
    from transloc3d.data.lidar.preprocess import SubmapPreprocess

    given = {k: getattr(args, k) for k in _PREPROCESS_OPTIONS if getattr(args, k) is not None}
    return SubmapPreprocess(**{"frame": WORLD, **given}) if given else None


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
    if pre is not None and args.sequence is not None:
        given = [f"--{k.replace('_', '-')}" for k in _PREPROCESS_OPTIONS if getattr(args, k)]
        raise InputError(
            f"index build: {', '.join(given)} apply to --root; a sequence's submaps were made "
            f"with the preprocessing in its sequence.json, and queries must be prepared alike"
        )
    ckpt = read_checkpoint(args.checkpoint)
    model = ckpt.build_model(args.device)
    start = time.perf_counter()
    if args.root is not None:
        if not args.dataset:
            raise InputError("index build: --root needs --dataset (a test set under ROOT)")
        from transloc3d.data.benchmark.protocol import build_test_sets
        from transloc3d.eval.evaluate import resolve_test_sets, set_descriptors

        name = resolve_test_sets(args.root, [args.dataset])[0]
        sets = build_test_sets(args.root, name)
        runs = list(range(len(sets.run_names)))
        if args.run:
            unknown = sorted(set(args.run) - set(sets.run_names))
            if unknown:
                raise InputError(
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
            raise InputError("index build: --dataset and --run go with --root, not --sequence")
        from transloc3d.data.lidar.sequence_file import load_prepared_sequence

        seq = load_prepared_sequence(args.sequence)
        pre = seq.preprocess
        desc = embed_files(model, seq.root, seq.files, args.batch_size, not args.quiet, "index")
        pos = seq.positions
        metas = [
            {"run": seq.run, "timestamp": int(t), "file": f}
            for t, f in zip(seq.timestamps_us, seq.files, strict=True)
        ]
        source = f"sequence {seq.path}"
    if len(desc) == 0:
        raise InputError(f"index build: {source} has no submaps")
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
    if args.max_distance is not None:
        index.set_threshold(args.max_distance, "set by hand (index build --max-distance)")
    index.save(args.out)
    built = time.perf_counter() - start - embedded
    print(
        f"wrote {args.out}: {len(index)} places from {source}, {index.descriptor_size}-d, "
        f"kind {index.spec.kind} {index.spec.params() or ''}".rstrip()
    )
    print(f"  descriptors {embedded:.1f} s, index {built:.2f} s")
    for line in _describe_index(index):
        print(f"  {line}")
    return 0


def _describe_index(index) -> list[str]:
    """What a user must know of an index to query it: frame, preprocessing, threshold."""
    from transloc3d.data.lidar.frames import describe_frame

    if index.preprocess is None:
        lines = ["no preprocessing stored: only prepared submaps can be queried"]
    else:
        pre = {k: v for k, v in index.preprocess.to_dict().items() if k != "frame"}
        lines = [f"frame: {describe_frame(index.preprocess.frame)}", f"raw scans: {pre}"]
    if index.threshold is None:
        lines.append("no match threshold: matches are not marked known / unknown")
    else:
        lines.append(
            f"match threshold {index.threshold:.4g}"
            + (f" ({index.threshold_source})" if index.threshold_source else "")
        )
    return lines


def _query_files(path: Path) -> list[Path]:
    """The clouds of a file or folder, in the order of the numbers in their names where they
    have them (as prepare-sequence orders scans), else by name."""
    from transloc3d.data.lidar.formats import CLOUD_SUFFIXES
    from transloc3d.data.lidar.poses import order_scans

    if path.is_dir():
        files = [p for p in path.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES and p.is_file()]
        if not files:
            raise MissingFileError(f"{path}: no {', '.join(CLOUD_SUFFIXES)} clouds")
        try:
            return order_scans(files, path).files
        except ValueError:
            return sorted(files)
    if not path.is_file():
        raise MissingFileError(f"{path}: cloud not found")
    return [path]


def _sequence_format(path: Path, fmt: str) -> str:
    """The prepare-sequence format of a folder or bag queried with poses."""
    from transloc3d.data.lidar.formats import CLOUD_SUFFIXES

    if fmt in ("kitti", "pcd", "ply", "rosbag"):
        return fmt
    if fmt == "submap":
        raise InputError("--poses: prepared submaps need no pose")
    if path.is_file() or (path / "metadata.yaml").is_file():
        return "rosbag"
    suffixes = {p.suffix.lower() for p in path.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES}
    if len(suffixes) != 1:
        raise InputError(f"{path}: give --format (clouds {sorted(suffixes) or 'none'})")
    return {".bin": "kitti", ".pcd": "pcd", ".ply": "ply"}[suffixes.pop()]


def _queries(args):
    """(name, points, pose, prepared) of each cloud to query, read one at a time."""
    from transloc3d.data.lidar.formats import read_cloud

    path, fmt = args.cloud, args.format
    with_poses = args.poses is not None or args.odom_topic is not None
    for opt in ("calib", "times", "extrinsic"):
        if getattr(args, opt) is not None and not with_poses:
            raise InputError(f"--{opt} goes with --poses (or --odom-topic)")
    if with_poses:
        from transloc3d.data.lidar.sequences import load_sequence

        if args.pose is not None:
            raise InputError("--pose is for one cloud; --poses gives the poses of many")
        seq = load_sequence(
            _sequence_format(path, fmt),
            path,
            args.poses,
            args.calib,
            args.times,
            topic=args.topic,
            odom_topic=args.odom_topic,
            extrinsic=args.extrinsic,
            pose_tolerance=args.pose_tolerance,
        )
        try:
            for i, label in enumerate(seq.labels):
                # seq.mats is shifted so that the first scan is at the origin: rotations kept.
                yield label, seq.read(i), seq.mats[i], False
        finally:
            seq.close()
        return
    if (
        fmt == "rosbag"
        or (path.is_dir() and (path / "metadata.yaml").is_file())
        or (path.suffix == ".bag")
    ):
        from transloc3d.data.lidar.rosbag import BagScans

        if args.topic is None:
            raise InputError("a bag needs --topic (the sensor_msgs/PointCloud2 topic)")
        scans = BagScans.open(path, args.topic)
        try:
            for i in range(len(scans.times_ns)):
                yield scans.label(i), scans.read(i), _one_pose(args, len(scans.times_ns)), False
        finally:
            scans.close()
        return
    files = _query_files(path)
    for f in files:
        points, prepared = read_cloud(f, fmt)
        yield str(f), points, _one_pose(args, len(files)), prepared


def _one_pose(args, count: int):
    from transloc3d.data.lidar.poses import pose_from_values

    if args.pose is None:
        return None
    if count != 1:
        raise InputError(f"--pose is the pose of one cloud, {count} are queried: use --poses")
    return pose_from_values(args.pose, "--pose")


def _stdin_query(args, line: str):
    """(name, points, pose, prepared) of one line of stdin: a path, optionally its pose."""
    from transloc3d.data.lidar.formats import read_cloud
    from transloc3d.data.lidar.poses import pose_from_values

    path, *pose = line.split()
    pose = pose_from_values([float(x) for x in pose], path) if pose else None
    points, prepared = read_cloud(Path(path), args.format)
    return path, points, pose, prepared


def _match_rows(ms) -> tuple[tuple, list[tuple]]:
    header = ("rank", "distance", "known", "position", "run", "timestamp", "file")
    rows = [
        (
            m.rank + 1,
            f"{m.distance:.4f}",
            {None: "-", True: "yes", False: "no"}[m.known],
            ", ".join(f"{v:.2f}" for v in m.position),
            m.meta.run,
            "" if m.meta.timestamp is None else m.meta.timestamp,
            m.meta.file,
        )
        for m in ms
    ]
    return header, rows


def _print_matches(name: str, ms) -> None:
    header, rows = _match_rows(ms)
    if ms and ms[0].known is False:
        name += "  (not a known place: the nearest is beyond the match threshold)"
    print(f"{name}:")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    for row in (header, *rows):
        print("  " + "  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)))


def _cmd_query(args: argparse.Namespace) -> int:
    import sys

    from transloc3d.retrieval.index import PlaceIndex
    from transloc3d.retrieval.index_file import PlaceIndexError
    from transloc3d.retrieval.recognizer import PlaceRecognizer

    if (args.cloud is None) != args.stdin:
        raise InputError("index query: give a CLOUD_OR_FOLDER, or --stdin (not both)")
    index = PlaceIndex.load(args.index)
    if len(index) == 0:
        raise PlaceIndexError(f"{args.index}: the database is empty (0 entries)")
    if args.nprobe is not None or args.ef_search is not None:
        index.set_search_params(nprobe=args.nprobe, ef_search=args.ef_search)
    rec = PlaceRecognizer.from_checkpoint(args.checkpoint, index, device=args.device)

    def answer(name, points, pose, prepared):
        return rec.query(
            points,
            args.k,
            prepared=prepared or args.prepared,
            name=name,
            pose=pose,
            threshold=args.max_distance,
        )

    about = {
        "index": str(args.index),
        "checkpoint": str(args.checkpoint),
        "k": args.k,
        "frame": None if index.preprocess is None else index.preprocess.frame,
        "threshold": index.threshold if args.max_distance is None else args.max_distance,
    }
    if args.stdin:
        if not args.json:
            for line in _describe_index(index):
                print(f"# {line}", flush=True)
        for line in sys.stdin:
            if not line.strip():
                continue
            try:
                name, *rest = _stdin_query(args, line)
                ms = answer(name, *rest)
            except (ValueError, OSError) as exc:  # one bad line does not end the session
                print(f"error: {exc}", file=sys.stderr, flush=True)
                continue
            if args.json:
                print(json.dumps({"file": name, "matches": [m.to_dict() for m in ms]}), flush=True)
            else:
                _print_matches(name, ms)
                sys.stdout.flush()
        return 0
    results = [(name, answer(name, *rest)) for name, *rest in _queries(args)]
    if args.json:
        doc = {
            **about,
            "queries": [{"file": f, "matches": [m.to_dict() for m in ms]} for f, ms in results],
        }
        print(json.dumps(doc, indent=2))
        return 0
    print(f"{args.index}: {len(index)} places; " + "; ".join(_describe_index(index)))
    for name, ms in results:
        _print_matches(name, ms)
    return 0
