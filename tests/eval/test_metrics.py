"""Recall metrics of the PointNetVLAD protocol on cases small enough to work out by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from transloc3d.data.benchmark.protocol import EvalSets
from transloc3d.eval.metrics import (
    N_MAX,
    average_pairs,
    evaluate_sets,
    exact_top_k,
    nearest_neighbours,
    one_percent_k,
    pair_recall,
)

# Five database descriptors on a line (2-D, second coordinate 0): distances are |x - q|.
DB5 = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0], [4, 0]])


def _q(*xs: float) -> np.ndarray:
    return np.array([[x, 0.0] for x in xs])


def test_nearest_neighbours_of_a_database_of_five():
    # 0.1 -> 0 (0.1), 1 (0.9), 2 (1.9), 3, 4;  3.8 -> 4 (0.2), 3 (0.8), 2, 1, 0;
    # 2.2 -> 2 (0.2), 3 (0.8), 1 (1.2), 4 (1.8), 0 (2.2).
    nn = nearest_neighbours(DB5, _q(0.1, 3.8, 2.2), 5)
    assert nn.tolist() == [[0, 1, 2, 3, 4], [4, 3, 2, 1, 0], [2, 3, 1, 4, 0]]
    assert nearest_neighbours(DB5, _q(2.2), 25).shape == (1, 5)  # k capped at the database


def test_pair_recall_of_a_database_of_five():
    # First true neighbour: query 0.1 has {2} at rank 3; 3.8 has {4} at rank 1; 2.2 has {1, 4}:
    # 1 is third, 4 fourth, so rank 3.
    truth = [np.array([2]), np.array([4]), np.array([1, 4])]
    r = pair_recall(DB5, _q(0.1, 3.8, 2.2), truth, database_run="d", query_run="q")
    assert r.queries == 3 and r.database_size == 5 and r.k_1pct == 1
    np.testing.assert_allclose(r.recall_at_n[:4], [1 / 3, 1 / 3, 1, 1])
    np.testing.assert_allclose(r.recall_at_n, [1 / 3, 1 / 3] + [1.0] * (N_MAX - 2))
    assert r.ar_1 == pytest.approx(1 / 3) and r.recall_1pct == pytest.approx(1 / 3)
    d = r.to_dict()
    assert (d["database_run"], d["query_run"], d["queries"]) == ("d", "q", 3)
    assert d["ar_1"] == pytest.approx(100 / 3)


def test_ties_in_distance_rank_the_lower_database_index_first():
    db = np.array([[0.0], [2.0], [2.0], [4.0]])
    # Query 1: distances 1, 1, 1, 3: entries 0, 1, 2 tie, lower index first.
    # Query 3: distances 3, 1, 1, 1: entries 1, 2, 3 tie.
    nn = nearest_neighbours(db, np.array([[1.0], [3.0]]), 4)
    assert nn.tolist() == [[0, 1, 2, 3], [1, 2, 3, 0]]
    # Truth {2} for query 1: rank 3 by the tie rule, so Recall@1 and @2 miss.
    r = pair_recall(db, np.array([[1.0]]), [np.array([2])])
    assert r.recall_at_n[:3].tolist() == [0.0, 0.0, 1.0]
    # Exactly equal descriptors tie at distance 0.
    same = np.ones((3, 4))
    assert nearest_neighbours(same, np.ones((1, 4)), 3).tolist() == [[0, 1, 2]]


def test_queries_without_a_true_neighbour_are_not_counted():
    truth = [np.array([2]), np.zeros(0, dtype=np.int64), np.array([4])]
    r = pair_recall(DB5, _q(0.1, 0.0, 3.8), truth)
    # Only queries 0.1 (rank 3) and 3.8 (rank 1) count.
    assert r.queries == 2
    np.testing.assert_allclose(r.recall_at_n[:3], [0.5, 0.5, 1.0])


@pytest.mark.parametrize(
    "n, k",
    [(1, 1), (49, 1), (50, 1), (51, 1), (149, 1), (150, 2), (151, 2), (249, 2), (250, 2)]
    + [(251, 3), (349, 3), (350, 4), (450, 4), (451, 5), (2500, 25)],
)
def test_one_percent_k_rounds_half_to_even(n, k):
    # round(n / 100): 0.5 -> 0 (then max with 1), 1.5 -> 2, 2.5 -> 2, 3.5 -> 4, 4.5 -> 4.
    assert one_percent_k(n) == k


@pytest.mark.parametrize("n, expected", [(149, 0.0), (150, 0.0), (250, 0.0), (251, 1.0)])
def test_ar_1pct_uses_the_rounded_k(n, expected):
    # Database 0, 1, ..., n-1 on a line, query at -1: the true neighbour 2 is the third
    # nearest, inside the top k only when k >= 3 (n = 251: round(2.51) = 3).
    db = np.arange(n, dtype=float)[:, None]
    r = pair_recall(db, np.array([[-1.0]]), [np.array([2])])
    assert r.k_1pct == one_percent_k(n)
    assert r.recall_1pct == expected
    assert r.recall_at_n[:3].tolist() == [0.0, 0.0, 1.0]


def _sets(descriptor_runs, query_indices, neighbours) -> EvalSets:
    names = [f"r{i}" for i in range(len(descriptor_runs))]
    files = [[f"{n}/{j}.bin" for j in range(len(d))] for n, d in zip(names, descriptor_runs)]
    pos = [np.zeros((len(d), 2)) for d in descriptor_runs]
    qi = [np.asarray(q, dtype=np.int64) for q in query_indices]
    return EvalSets("hand", Path("."), names, files, pos, qi, neighbours)


def test_averaging_is_over_pairs_and_a_pair_without_valid_query_is_left_out():
    # Run 0: database (0), (10); queries: entry 0.  Run 1: (0.4), (9), (20); queries: all.
    # Run 2: (100); its query has no true neighbour in either database.
    runs = [np.array([[0.0], [10.0]]), np.array([[0.4], [9.0], [20.0]]), np.array([[100.0]])]
    e = np.zeros(0, dtype=np.int64)
    a = np.array
    neighbours = {
        # query run 1 against database 0: queries 0.4 -> {0} hit; 9 -> {0} (nearest is 10: miss
        # at 1, hit at 2); 20 -> no true neighbour, not counted.  Recall@1 = 1/2.
        (1, 0): [a([0]), a([0]), e],
        # query run 0 (entry 0 = 0.0) against database 1: nearest is 0.4 (entry 0): hit.
        (0, 1): [a([0])],
        # query run 2 has no true neighbour anywhere; run 0 and 1 none in database 2.
        (2, 0): [e],
        (2, 1): [e],
        (0, 2): [e],
        (1, 2): [e, e, e],
    }
    sets = _sets(runs, [[0], [0, 1, 2], [0]], neighbours)
    res = evaluate_sets(sets, runs)
    by_pair = {(p.database_run, p.query_run): p for p in res.pairs}
    assert len(res.pairs) == 6
    assert by_pair[("r0", "r1")].queries == 2 and by_pair[("r0", "r1")].ar_1 == 0.5
    assert by_pair[("r1", "r0")].queries == 1 and by_pair[("r1", "r0")].ar_1 == 1.0
    for key in [("r0", "r2"), ("r1", "r2"), ("r2", "r0"), ("r2", "r1")]:
        assert by_pair[key].queries == 0 and by_pair[key].recall_at_n is None
        assert by_pair[key].to_dict()["ar_1"] is None
    # Mean over the two counted pairs, (50 + 100) / 2, not over the 3 queries (2 / 3).
    assert res.ar_1 == pytest.approx(75.0)
    assert res.recall_at_n[1] == pytest.approx(100.0)
    assert res.ar_1pct == pytest.approx(75.0)  # k = 1 for these sizes
    assert len(res.counted_pairs) == 2 and res.to_dict()["pairs_counted"] == 2


def test_no_counted_pair_gives_no_figures():
    res = average_pairs("empty", [pair_recall(DB5, _q(0.0), [np.zeros(0, dtype=np.int64)])])
    assert res.ar_1 is None and res.ar_1pct is None and res.recall_at_n is None


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="do not match"):
        nearest_neighbours(DB5, np.zeros((1, 3)), 1)
    with pytest.raises(ValueError, match="neighbour lists"):
        pair_recall(DB5, _q(0.0, 1.0), [np.array([0])])


@pytest.mark.parametrize("k", [1, 5, 25])
def test_exact_top_k_matches_brute_force_with_duplicates_and_limits(k):
    rng = np.random.default_rng(k)
    db = rng.normal(size=(300, 16))
    db[100:110] = db[5]  # exact ties: equal distances must rank the lower index first
    db[200] = db[7] + 1e-12  # a near tie the GEMM form cannot resolve
    qs = np.concatenate([rng.normal(size=(40, 16)), db[[5, 7, 150]]])
    limit = rng.integers(1, 301, len(qs))
    for lim in (None, limit):
        idx, dist = exact_top_k(db, qs, k, lim)
        for i, q in enumerate(qs):
            d = np.sqrt(((db - q) ** 2).sum(1))
            if lim is not None:
                d[lim[i] :] = np.inf
            # Brute force: sort by (distance, index), the tie rule.
            want = np.lexsort((np.arange(len(db)), d))[:k]
            finite = np.isfinite(d[want])
            assert idx[i][finite].tolist() == want[finite].tolist()
            np.testing.assert_allclose(dist[i][finite], d[want][finite], rtol=0, atol=1e-12)
