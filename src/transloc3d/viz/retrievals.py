"""Queries and their nearest database submaps, framed green (a true neighbour under the protocol,
<= 25 m) or red, as in the paper's retrieval figures.

Correctness is the protocol's own decision, ``EvalSets.neighbours[(q, d)]``, not a distance
recomputed here; the metric distance in each caption is the planar (northing, easting) one.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError
from transloc3d.viz.figure import new_figure, save_png

#: Frame colours: a retrieval that is / is not a true neighbour, and the query itself.
CORRECT = "#1a9641"
WRONG = "#d7191c"
QUERY = "#303030"


def retrieval_correct(top: np.ndarray, true_neighbours: Sequence[np.ndarray]) -> np.ndarray:
    """(q, k) booleans: is ``top[i, j]`` (a database index) among ``true_neighbours[i]``?"""
    top = np.asarray(top)
    if top.ndim != 2:
        raise InputError(f"top must be (queries, k) database indices, got shape {top.shape}")
    if len(true_neighbours) != len(top):
        raise InputError(f"{len(top)} queries but {len(true_neighbours)} neighbour lists")
    return np.stack(
        [np.isin(row, np.asarray(t, dtype=np.int64)) for row, t in zip(top, true_neighbours)]
    ).reshape(top.shape)


def frame_colours(correct: np.ndarray) -> list[list[str]]:
    """The frame colour of every retrieval: :data:`CORRECT` or :data:`WRONG`."""
    return [[CORRECT if c else WRONG for c in row] for row in np.asarray(correct, dtype=bool)]


@dataclass
class Retrieved:
    """One database submap returned for a query."""

    file: str
    index: int
    descriptor_distance: float
    metres: float
    correct: bool


@dataclass
class QueryRetrievals:
    """A query submap and its nearest database submaps, best first."""

    file: str
    #: Row of the query in its run's database, and its rank among that run's queries.
    index: int
    query_rank: int
    retrieved: list[Retrieved] = field(default_factory=list)
    #: Metres to the nearest database submap (the best any retrieval could do).
    nearest_metres: float = float("nan")


def resolve_pair(sets, pair: Sequence[str] | None) -> tuple[int, int]:
    """(database run, query run) indices of ``pair`` (two run names; default: the first pair of
    ``sets.pairs()`` whose query run has a query with a true neighbour)."""
    names = list(sets.run_names)
    if pair is not None:
        if len(pair) != 2:
            raise InputError(f"--pair needs DB_RUN QUERY_RUN, got {list(pair)}")
        missing = [p for p in pair if p not in names]
        if missing:
            raise InputError(f"run(s) {missing} not in test set {sets.name!r} (runs: {names})")
        d, q = names.index(pair[0]), names.index(pair[1])
        if d == q:
            raise InputError(f"--pair: database and query runs must differ, got {pair[0]!r} twice")
        return d, q
    for d, q in sets.pairs():
        if any(len(t) for t in sets.neighbours[(q, d)]):
            return d, q
    raise InputError(f"test set {sets.name!r}: no query has a true neighbour in any database")


def pick_queries(sets, db_run: int, query_run: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` ranks among the queries of ``query_run`` that have a true neighbour in the
    database of ``db_run``, drawn without replacement (seeded) and sorted."""
    if count < 1:
        raise InputError(f"--queries must be positive, got {count}")
    lists = sets.neighbours[(query_run, db_run)]
    valid = np.array([k for k, t in enumerate(lists) if len(t)], dtype=np.int64)
    if valid.size == 0:
        raise InputError(
            f"test set {sets.name!r}: no query of run {sets.run_names[query_run]!r} has a true "
            f"neighbour in the database of run {sets.run_names[db_run]!r}"
        )
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(valid, size=min(count, valid.size), replace=False))


def find_retrievals(
    model,
    sets,
    db_run: int,
    query_run: int,
    query_ranks: Sequence[int],
    top: int = 4,
    batch_size: int = 16,
    progress: bool = False,
) -> list[QueryRetrievals]:
    """Embed the database of ``db_run`` and the chosen queries with ``model``, and return each
    query's ``top`` nearest database submaps with distances and correctness."""
    from transloc3d.eval.descriptors import embed_files
    from transloc3d.eval.metrics import nearest_neighbours

    if top < 1:
        raise InputError(f"top must be positive, got {top}")
    db_files = sets.db_files[db_run]
    q_rows = np.asarray(sets.query_indices[query_run])[np.asarray(query_ranks, dtype=np.int64)]
    q_files = [sets.db_files[query_run][i] for i in q_rows]
    db = embed_files(model, sets.root, db_files, batch_size, progress, "database")
    qs = embed_files(model, sets.root, q_files, batch_size, progress, "queries")
    nn = nearest_neighbours(db, qs, top)
    truth = [sets.neighbours[(query_run, db_run)][k] for k in query_ranks]
    correct = retrieval_correct(nn, truth)
    db_pos = sets.db_positions[db_run]
    out = []
    for i, (rank, row) in enumerate(zip(query_ranks, q_rows)):
        q_pos = sets.db_positions[query_run][row]
        metres = np.hypot(*(db_pos - q_pos).T)
        item = QueryRetrievals(q_files[i], int(row), int(rank), nearest_metres=float(metres.min()))
        for j, d in enumerate(nn[i]):
            item.retrieved.append(
                Retrieved(
                    db_files[d],
                    int(d),
                    float(np.linalg.norm(db[d].astype(np.float64) - qs[i])),
                    float(metres[d]),
                    bool(correct[i, j]),
                )
            )
        out.append(item)
    return out


def _cloud_panel(ax, points: np.ndarray, frame: str, width: float) -> None:
    order = np.argsort(points[:, 2])  # higher points drawn over lower ones
    ax.scatter(points[order, 0], points[order, 1], c=points[order, 2], s=1.5, cmap="viridis", lw=0)
    ax.set_aspect("equal")
    ax.set_xlim(-1.02, 1.02)
    ax.set_ylim(-1.02, 1.02)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_edgecolor(frame)
        spine.set_linewidth(width)


def _distance(value: float) -> str:
    # Three decimals read best for trained models (0.1-2); an untrained one can give 1e-5.
    return f"{value:.3f}" if value >= 0.01 else f"{value:.2e}"


def _short(file: str) -> str:
    """run/…/timestamp of a benchmark path, without the folder and extension."""
    parts = Path(file).parts
    run = parts[-3] if len(parts) >= 3 else ""
    return f"{run} {Path(file).stem}".strip()


def draw_retrievals(
    results: Sequence[QueryRetrievals],
    root: str | os.PathLike,
    path: str | os.PathLike,
    title: str | None = None,
    radius: float = 25.0,
) -> Path:
    """One row per query: the query then its retrievals (top views, colour = height), each
    retrieval framed green if it is a true neighbour and red otherwise; returns the PNG path."""
    from matplotlib.lines import Line2D

    from transloc3d.data.benchmark.files import read_bin

    results = list(results)
    if not results or not all(r.retrieved for r in results):
        raise InputError("draw_retrievals needs at least one query, each with a retrieval")
    k = max(len(r.retrieved) for r in results)
    root = Path(root)
    fig = new_figure(2.5 * (k + 1) + 0.3, 3.3 * len(results) + 0.9)
    grid = fig.add_gridspec(len(results), k + 1, wspace=0.08)
    for row, item in enumerate(results):
        ax = fig.add_subplot(grid[row, 0])
        _cloud_panel(ax, read_bin(root / item.file), QUERY, 1.5)
        first = next((j for j, r in enumerate(item.retrieved) if r.correct), None)
        found = f"top {first + 1}" if first is not None else f"not in top {len(item.retrieved)}"
        ax.set_title(f"query {row + 1}", fontsize=10, weight="bold")
        ax.set_xlabel(
            f"{_short(item.file)}\nfirst true neighbour: {found}\n"
            f"nearest database submap: {item.nearest_metres:.1f} m",
            fontsize=8,
        )
        for j, ret in enumerate(item.retrieved):
            ax = fig.add_subplot(grid[row, j + 1])
            colour = CORRECT if ret.correct else WRONG
            _cloud_panel(ax, read_bin(root / ret.file), colour, 4.0)
            # The tick or cross repeats the frame's verdict for readers who cannot tell the colours.
            mark = "✓" if ret.correct else "✗"
            ax.set_title(
                f"{mark} top {j + 1}: {ret.metres:.1f} m", fontsize=10, color=colour, weight="bold"
            )
            ax.set_xlabel(
                f"{_short(ret.file)}\ndescriptor distance {_distance(ret.descriptor_distance)}",
                fontsize=8,
            )
    hits = sum(r.retrieved[0].correct for r in results)
    handles = [
        Line2D([], [], color=CORRECT, lw=4, label=f"true neighbour (≤ {radius:g} m)"),
        Line2D([], [], color=WRONG, lw=4, label=f"not a true neighbour (> {radius:g} m)"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=9, frameon=False)
    head = title or "Top retrievals"
    fig.suptitle(
        f"{head}\ntop 1 correct for {hits} of {len(results)} queries; "
        "points seen from above, colour = height",
        fontsize=11,
    )
    return save_png(fig, path)


def show_retrievals(
    checkpoint: str | os.PathLike,
    root: str | os.PathLike,
    dataset: str,
    out: str | os.PathLike,
    queries: int = 4,
    pair: Sequence[str] | None = None,
    seed: int = 0,
    top: int = 4,
    batch_size: int = 16,
    device: str = "cpu",
    progress: bool = False,
) -> Path:
    """The retrieval picture of a checkpoint on test set ``dataset`` under ``root``: ``queries``
    seeded queries of one (database run, query run) pair and their ``top`` retrievals."""
    from transloc3d.data.benchmark.protocol import build_test_sets
    from transloc3d.models.checkpoint import load_model
    from transloc3d.viz.figure import check_png_path

    check_png_path(out)  # before minutes of descriptors
    if queries < 1 or top < 1:
        raise InputError(f"--queries and --top must be positive, got {queries} and {top}")
    model = load_model(checkpoint, device)
    sets = build_test_sets(root, dataset)
    d, q = resolve_pair(sets, pair)
    ranks = pick_queries(sets, d, q, queries, seed)
    results = find_retrievals(model, sets, d, q, ranks, top, batch_size, progress)
    title = (
        f"{model.config.name} ({_checkpoint_label(checkpoint)}) on {sets.name}: "
        f"database {sets.run_names[d]}, queries from {sets.run_names[q]}"
    )
    return draw_retrievals(results, root, out, title, sets.neighbour_radius)


def _checkpoint_label(path: str | os.PathLike) -> str:
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name
