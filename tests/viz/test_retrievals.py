"""Retrieval pictures: correctness from the protocol's neighbour lists, query picks, the ranking
against a brute-force oracle, frame colours in the PNG, and the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.viz.conftest import tiny_model
from tests.viz.helpers import count_colour, hex_rgb, png_size, read_rgb
from transloc3d.data.benchmark.files import read_bin
from transloc3d.data.benchmark.protocol import EvalSets, build_test_sets
from transloc3d.viz.retrievals import (
    CORRECT,
    WRONG,
    QueryRetrievals,
    Retrieved,
    draw_retrievals,
    find_retrievals,
    frame_colours,
    pick_queries,
    resolve_pair,
    retrieval_correct,
)


def test_retrieval_correct_by_hand():
    top = np.array([[3, 1, 0], [2, 2, 5], [7, 8, 9]])
    truth = [np.array([1, 4]), np.array([], dtype=np.int64), np.array([9, 7])]
    expected = np.array([[False, True, False], [False, False, False], [True, False, True]])
    got = retrieval_correct(top, truth)
    np.testing.assert_array_equal(got, expected)
    assert frame_colours(got) == [
        [WRONG, CORRECT, WRONG],
        [WRONG, WRONG, WRONG],
        [CORRECT, WRONG, CORRECT],
    ]
    with pytest.raises(ValueError, match="3 queries but 2 neighbour lists"):
        retrieval_correct(top, truth[:2])
    with pytest.raises(ValueError, match=r"\(queries, k\)"):
        retrieval_correct(np.array([1, 2]), truth)


def _sets(neighbours: dict, runs=("a", "b", "c")) -> EvalSets:
    n = len(runs)
    return EvalSets(
        "hand",
        Path("."),
        list(runs),
        [[f"{r}/{i}.bin" for i in range(5)] for r in runs],
        [np.zeros((5, 2)) for _ in runs],
        [np.arange(4) for _ in runs],
        {
            (q, d): neighbours.get((q, d), [np.array([], np.int64)] * 4)
            for q in range(n)
            for d in range(n)
            if q != d
        },
    )


def test_resolve_pair_by_name_and_default():
    empty = [np.array([], np.int64)] * 4
    # Pairs are ordered (0, 1), (0, 2), (1, 0)...; only query run 2 against database 0 has one.
    sets = _sets({(2, 0): [*empty[:3], np.array([1])], (1, 0): empty})
    assert resolve_pair(sets, None) == (0, 2)
    assert resolve_pair(sets, ["c", "b"]) == (2, 1)
    with pytest.raises(ValueError, match=r"\['zz'\] not in test set 'hand'"):
        resolve_pair(sets, ["a", "zz"])
    with pytest.raises(ValueError, match="must differ"):
        resolve_pair(sets, ["a", "a"])
    with pytest.raises(ValueError, match="no query has a true neighbour"):
        resolve_pair(_sets({}), None)


def test_pick_queries_only_those_with_a_true_neighbour():
    lists = [np.array([0]), np.array([], np.int64), np.array([2, 3]), np.array([4])]
    sets = _sets({(1, 0): lists})
    for seed in range(5):
        picks = pick_queries(sets, 0, 1, 2, seed)
        assert len(picks) == 2 and set(picks) <= {0, 2, 3} and list(picks) == sorted(picks)
    np.testing.assert_array_equal(pick_queries(sets, 0, 1, 2, 7), pick_queries(sets, 0, 1, 2, 7))
    np.testing.assert_array_equal(pick_queries(sets, 0, 1, 10), [0, 2, 3])
    with pytest.raises(ValueError, match="--queries must be positive"):
        pick_queries(sets, 0, 1, 0)
    with pytest.raises(ValueError, match="no query of run 'a' has a true neighbour"):
        pick_queries(sets, 1, 0, 2)


def test_find_retrievals_against_brute_force(mini_root):
    model = tiny_model()
    sets = build_test_sets(mini_root, "synthetic")
    d, q = 1, 0
    ranks = pick_queries(sets, d, q, 4, seed=1)
    results = find_retrievals(model, sets, d, q, ranks, top=3)

    # Oracle: descriptors from embed on the raw clouds, numpy distances, stable argsort; truth
    # from the positions and the protocol's 25 m radius.
    def desc(files):
        clouds = [torch.from_numpy(read_bin(mini_root / f)).float() for f in files]
        return model.embed(clouds).double().numpy()

    db = desc(sets.db_files[d])
    for item, rank in zip(results, ranks):
        row = sets.query_indices[q][rank]
        assert item.file == sets.db_files[q][row]
        qd = desc([item.file])[0]
        dist = np.sqrt(((db - qd) ** 2).sum(1))
        order = np.argsort(dist, kind="stable")[:3]
        assert [r.index for r in item.retrieved] == order.tolist()
        metres = np.linalg.norm(sets.db_positions[d] - sets.db_positions[q][row], axis=1)
        for r in item.retrieved:
            assert r.file == sets.db_files[d][r.index]
            assert r.descriptor_distance == pytest.approx(dist[r.index], rel=1e-4, abs=1e-6)
            assert r.metres == pytest.approx(metres[r.index])
            assert r.correct == bool(metres[r.index] <= 25.0)
        assert item.nearest_metres == pytest.approx(metres.min())


def _hand_results(mini_root, verdicts) -> list[QueryRetrievals]:
    sets = build_test_sets(mini_root, "synthetic")
    files = sets.db_files[0]
    rets = [Retrieved(files[j], j, 0.1 * j, 10.0 + j, v) for j, v in enumerate(verdicts)]
    return [QueryRetrievals(sets.db_files[1][1], 1, 0, rets, 3.0)]


def test_frames_in_the_picture_follow_correctness(mini_root, tmp_path):
    green, red = hex_rgb(CORRECT), hex_rgb(WRONG)
    right = read_rgb(
        draw_retrievals(_hand_results(mini_root, [True] * 4), mini_root, tmp_path / "right.png")
    )
    # The legend's two swatches are the only red there.
    assert count_colour(right, red) < 300 and count_colour(right, green) > 4000
    wrong = read_rgb(
        draw_retrievals(_hand_results(mini_root, [False] * 4), mini_root, tmp_path / "wrong.png")
    )
    # Legend swatch only: no frame or caption in green.
    assert count_colour(wrong, green) < 300 and count_colour(wrong, red) > 4000
    mixed_path = draw_retrievals(
        _hand_results(mini_root, [True, False, False, True]),
        mini_root,
        tmp_path / "mixed.png",
        title="hand",
    )
    mixed = read_rgb(mixed_path)
    g, r = count_colour(mixed, green), count_colour(mixed, red)
    assert 0.8 < g / r < 1.25  # two frames and two captions of each
    assert g < 0.7 * count_colour(right, green)
    assert png_size(mixed_path) == (1280, 420)  # (2.5 * 5 + 0.3) x (3.3 * 1 + 0.9) in at 100 dpi


def test_draw_refuses_empty(mini_root, tmp_path):
    with pytest.raises(ValueError, match="at least one query"):
        draw_retrievals([], mini_root, tmp_path / "x.png")


def test_cli_show_retrievals(mini_root, checkpoints, tmp_path, viz_main, capsys):
    out = tmp_path / "pics" / "ret.png"
    rc = viz_main(
        [
            "show",
            "retrievals",
            "--checkpoint",
            str(checkpoints["tiny"]),
            "--root",
            str(mini_root),
            "--dataset",
            "synthetic",
            "--queries",
            "2",
            "--pair",
            "run02",
            "run00",
            "--out",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert f"wrote {out}" in capsys.readouterr().out
    assert png_size(out) == (1280, 750)  # 2 rows: 3.3 * 2 + 0.9 in


@pytest.mark.parametrize(
    "change, message",
    [
        ({"--checkpoint": "missing.pt"}, "missing.pt: checkpoint not found"),
        ({"--pair": ["run00", "run09"]}, r"\['run09'\] not in test set 'synthetic'"),
        ({"--dataset": "nope"}, "unknown test set 'nope'"),
        ({"--out": "ret.jpg"}, r"ret\.jpg: expected a \.png"),
        ({"--queries": "0"}, "--queries and --top must be positive"),
    ],
)
def test_cli_show_retrievals_refusals(
    mini_root, checkpoints, tmp_path, viz_main, capsys, change, message
):
    args = {
        "--checkpoint": str(checkpoints["tiny"]),
        "--root": str(mini_root),
        "--dataset": "synthetic",
        "--out": str(tmp_path / "ret.png"),
    }
    for key, value in change.items():
        args[key] = str(tmp_path / value) if key in ("--checkpoint", "--out") else value
    argv = ["show", "retrievals"]
    for key, value in args.items():
        argv += [key, *value] if isinstance(value, list) else [key, value]
    assert viz_main(argv) == 2
    import re

    assert re.search(message, capsys.readouterr().err)
    assert not list(tmp_path.glob("*.png"))
