"""Recall metrics of the PointNetVLAD protocol (Recall@N over ordered run pairs, AR@1%),
shared by training's validation and by evaluation.

For every ordered pair (database run, query run) of different runs, each query with at least one
true neighbour in that database is counted; Recall@N is the share of them whose first true
neighbour is among the N nearest descriptors (Euclidean), and AR@1% is Recall@k with
``k = max(round(|database| / 100), 1)`` (Python's round: ties to even). Both are averaged over
the pairs that count at least one query. Distances are exact: the ||a||^2 - 2ab + ||b||^2
expansion only proposes candidates, which are then measured by their differences, and equal
distances rank the lower database index first, so ties are decided the same way on every
machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from transloc3d.errors import InputError

#: Recall@1..N_MAX is reported, as the paper's Recall@N figures.
N_MAX = 25


def one_percent_k(database_size: int) -> int:
    """The number of neighbours AR@1% looks at: ``max(round(n / 100), 1)``."""
    return max(int(round(database_size / 100)), 1)


def exact_top_k(
    database, queries, k: int, limit: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(indices, distances), each (q, min(k, n)): the k nearest database rows of each query by
    exact Euclidean distance (float64), equal distances ranking the lower index first.

    ``limit[i]``: only the first ``limit[i]`` database rows are candidates for query i (rows
    without enough candidates get distance inf). Candidates are found with GEMM-based
    distances, then the nearest ``k + 8`` are measured exactly and ranked; a query whose k-th
    exact distance is not clearly below every distance left out (float64 rounding of the
    GEMM form is ~1e-13 relative, the margin 1e-9) is ranked over the whole database exactly.
    """
    db = torch.as_tensor(np.asarray(database), dtype=torch.float64)
    qs = torch.as_tensor(np.asarray(queries), dtype=torch.float64)
    if db.ndim != 2 or qs.ndim != 2 or db.shape[1] != qs.shape[1]:
        raise InputError(f"descriptor shapes {tuple(db.shape)} and {tuple(qs.shape)} do not match")
    n, dim = db.shape
    k = min(k, n)
    idx_out = np.zeros((qs.shape[0], k), dtype=np.int64)
    dist_out = np.zeros((qs.shape[0], k))
    if k == 0 or qs.shape[0] == 0:
        return idx_out, dist_out
    m = min(n, k + 8)
    db_sq = (db * db).sum(1)
    db_sq_max = float(db_sq.max())
    cols = torch.arange(n)
    lim = None if limit is None else torch.as_tensor(np.asarray(limit), dtype=torch.int64)
    step = max(1, min(4_000_000 // n, 8_000_000 // (m * dim)))
    for s in range(0, qs.shape[0], step):
        q = qs[s : s + step]
        q_sq = (q * q).sum(1)
        approx = (q_sq[:, None] - 2.0 * (q @ db.T) + db_sq[None, :]).clamp_min_(0.0)
        hidden = None
        if lim is not None:
            hidden = cols[None, :] >= lim[s : s + step, None]
            approx[hidden] = torch.inf
        cand_d, cand = torch.topk(approx, m, dim=1, largest=False)
        exact = torch.sqrt(((q[:, None, :] - db[cand]) ** 2).sum(-1))
        exact[torch.isinf(cand_d)] = torch.inf
        cand_np, exact_np = cand.numpy(), exact.numpy()
        order = np.lexsort((cand_np, exact_np), axis=-1)[:, :k]
        top_i = np.take_along_axis(cand_np, order, 1)
        top_d = np.take_along_axis(exact_np, order, 1)
        if m < n:
            # Everything left out is at least this far (squared) by the GEMM form.
            boundary = cand_d[:, -1].numpy()
            margin = 1e-9 * (q_sq.numpy() + db_sq_max + 1.0)
            unsure = ~(top_d[:, -1] ** 2 < boundary - margin) & np.isfinite(boundary)
            for r in np.flatnonzero(unsure):
                d = torch.cdist(q[r : r + 1], db, compute_mode="donot_use_mm_for_euclid_dist")[0]
                if hidden is not None:
                    d[hidden[r]] = torch.inf
                full = torch.sort(d, stable=True)
                top_i[r], top_d[r] = full.indices[:k].numpy(), full.values[:k].numpy()
        idx_out[s : s + step], dist_out[s : s + step] = top_i, top_d
    return idx_out, dist_out


def nearest_neighbours(database: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(q, min(k, n)) indices of the k nearest database rows of each query (Euclidean, exact;
    ties: lower index first); see :func:`exact_top_k`."""
    return exact_top_k(database, queries, k)[0]


@dataclass
class PairRecall:
    """One (database run, query run) pair."""

    database_run: str
    query_run: str
    database_size: int
    #: Queries with at least one true neighbour in this database (the ones counted).
    queries: int
    #: (N_MAX,) shares in [0, 1] of Recall@1..N_MAX; None when no query counts.
    recall_at_n: np.ndarray | None
    #: Share with a true neighbour among the ``k_1pct`` nearest; None when no query counts.
    recall_1pct: float | None
    k_1pct: int

    @property
    def ar_1(self) -> float | None:
        return None if self.recall_at_n is None else float(self.recall_at_n[0])

    def to_dict(self) -> dict:
        return {
            "database_run": self.database_run,
            "query_run": self.query_run,
            "database_size": self.database_size,
            "queries": self.queries,
            "ar_1": None if self.ar_1 is None else 100.0 * self.ar_1,
            "ar_1pct": None if self.recall_1pct is None else 100.0 * self.recall_1pct,
            "k_1pct": self.k_1pct,
        }


def pair_recall(
    database: np.ndarray,
    queries: np.ndarray,
    true_neighbours: list[np.ndarray],
    n_max: int = N_MAX,
    database_run: str = "",
    query_run: str = "",
) -> PairRecall:
    """Recall@1..n_max and AR@1% of one pair; ``true_neighbours[i]`` are the database indices
    within the radius of query i (queries with none are not counted)."""
    if len(true_neighbours) != len(queries):
        raise InputError(f"{len(queries)} queries but {len(true_neighbours)} neighbour lists")
    n_db = len(database)
    k1 = one_percent_k(n_db)
    valid = [i for i, t in enumerate(true_neighbours) if len(t)]
    if not valid or n_db == 0:
        return PairRecall(database_run, query_run, n_db, 0, None, None, k1)
    top = nearest_neighbours(database, np.asarray(queries)[valid], max(n_max, k1))
    hits = np.stack([np.isin(top[j], true_neighbours[i]) for j, i in enumerate(valid)])
    # Rank of the first true neighbour (n_db when none is among the retrieved).
    first = np.where(hits.any(1), hits.argmax(1), n_db)
    recall = np.array([(first < n).mean() for n in range(1, n_max + 1)])
    return PairRecall(
        database_run, query_run, n_db, len(valid), recall, float((first < k1).mean()), k1
    )


@dataclass
class RecallResult:
    """Metrics of one evaluation set, averaged over its pairs; percent as the paper prints them."""

    name: str
    ar_1: float | None
    ar_1pct: float | None
    #: (N_MAX,) Recall@1..N_MAX in percent.
    recall_at_n: np.ndarray | None
    pairs: list[PairRecall] = field(default_factory=list)

    @property
    def counted_pairs(self) -> list[PairRecall]:
        return [p for p in self.pairs if p.queries]

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "ar_1": self.ar_1,
            "ar_1pct": self.ar_1pct,
            "recall_at_n": None if self.recall_at_n is None else self.recall_at_n.tolist(),
            "pairs_counted": len(self.counted_pairs),
            "pairs": [p.to_dict() for p in self.pairs],
        }


def average_pairs(name: str, pairs: list[PairRecall]) -> RecallResult:
    """Average Recall@N and AR@1% over the pairs that count a query (percent)."""
    counted = [p for p in pairs if p.queries]
    if not counted:
        return RecallResult(name, None, None, None, list(pairs))
    curve = 100.0 * np.mean([p.recall_at_n for p in counted], axis=0)
    one_pct = 100.0 * float(np.mean([p.recall_1pct for p in counted]))
    return RecallResult(name, float(curve[0]), one_pct, curve, list(pairs))


def evaluate_sets(sets, descriptors: list[np.ndarray], n_max: int = N_MAX) -> RecallResult:
    """Metrics of an :class:`~transloc3d.data.benchmark.protocol.EvalSets` given each run's database
    descriptors (``descriptors[r]`` is (len(sets.db_files[r]), D)); a run's queries are rows
    ``sets.query_indices[r]`` of its own database."""
    if len(descriptors) != len(sets.run_names):
        raise InputError(f"{len(descriptors)} descriptor arrays for {len(sets.run_names)} runs")
    for r, (d, files) in enumerate(zip(descriptors, sets.db_files, strict=True)):
        if len(d) != len(files):
            raise InputError(f"run {sets.run_names[r]}: {len(d)} descriptors, {len(files)} submaps")
    pairs = []
    for d, q in sets.pairs():
        queries = np.asarray(descriptors[q])[sets.query_indices[q]]
        pairs.append(
            pair_recall(
                descriptors[d],
                queries,
                sets.neighbours[(q, d)],
                n_max,
                sets.run_names[d],
                sets.run_names[q],
            )
        )
    return average_pairs(sets.name, pairs)
