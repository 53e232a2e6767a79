"""ARF pictures: dominant branch and shares against hand-made weights, branch names against the
paper's table, voxel centres against the points, a model forced to one branch, refusals, CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.viz.conftest import tiny_model
from tests.viz.helpers import count_colour, hex_rgb, png_size, read_rgb
from transloc3d.data.benchmark.files import read_bin
from transloc3d.data.benchmark.protocol import build_test_sets
from transloc3d.models.config import TransLoc3DConfig
from transloc3d.viz.arf import (
    BRANCH_COLOURS,
    ArfMap,
    arf_maps,
    branch_names,
    branch_shares,
    check_arf_model,
    dominant_branch,
    draw_arf,
)


def test_dominant_branch_by_hand():
    # (N=4, branches=3, C=2). Voxel 0: branch 2 has the highest single channel (0.8) but branch
    # 1 the highest mean over channels (0.5 vs 0.4).
    w = torch.tensor(
        [
            [[0.2, 0.2], [0.5, 0.5], [0.0, 0.8]],  # means 0.2, 0.5, 0.4 -> 1
            [[0.1, 0.1], [0.1, 0.1], [0.8, 0.8]],  # -> 2
            [[0.4, 0.4], [0.4, 0.4], [0.2, 0.2]],  # tie b0 = b1 -> the lower, 0
            [[0.0, 0.9], [0.5, 0.05], [0.5, 0.05]],  # means 0.45, 0.275, 0.275 -> 0
        ]
    )
    assert w[0, 2].max() > w[0, 1].max()  # the max over channels would pick branch 2
    np.testing.assert_array_equal(dominant_branch(w), [1, 2, 0, 0])
    np.testing.assert_array_equal(dominant_branch(w.numpy()), [1, 2, 0, 0])
    with pytest.raises(ValueError, match=r"\(N, branches, C\)"):
        dominant_branch(torch.zeros(4, 3))


def test_branch_shares_by_hand():
    np.testing.assert_allclose(branch_shares(np.array([0, 0, 2, 1]), 3), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(branch_shares(np.array([3, 3]), 5), [0, 0, 0, 1, 0])
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        branch_shares(np.array([0, 3]), 3)
    with pytest.raises(ValueError, match="no voxels"):
        branch_shares(np.array([], dtype=np.int64), 3)


def test_branch_names_are_the_papers():
    assert branch_names(TransLoc3DConfig()) == [
        "b0: identity (RF 1)",
        "b1: 1³+3³ (RF 3)",
        "b2: 3³+3³ (RF 5)",
        "b3: 1³+5³+3³ (RF 7)",
        "b4: 1³+5³+5³ (RF 9)",
    ]
    assert branch_names(TransLoc3DConfig(branches=3, dilated=True)) == [
        "b0: identity (RF 1)",
        "b1: 1³+3³ (RF 3)",
        "b2: 1³+3³ d2 (RF 5)",
    ]


@pytest.mark.parametrize(
    "which, message",
    [
        ("mink", "'minkloc3d' has no ARF module"),
        ("no_arf", r"no ARF module \(arf: false"),
        ("no_rw", r"reweighting: false"),
    ],
)
def test_models_without_branch_weights_are_refused(which, message):
    from transloc3d.models import build_model

    if which == "mink":
        model = build_model({"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16})
    else:
        model = tiny_model(**({"arf": False} if which == "no_arf" else {"reweighting": False}))
    with pytest.raises(ValueError, match=message):
        check_arf_model(model)
    with pytest.raises(ValueError, match=message):
        arf_maps(model, [np.zeros((10, 3))])


def _clouds(mini_root, n=2):
    sets = build_test_sets(mini_root, "synthetic")
    return [read_bin(mini_root / f) for f in sets.db_files[0][:n]]


def test_arf_maps_voxels_and_weights(mini_root):
    model = tiny_model().train()
    clouds = _clouds(mini_root)
    maps = arf_maps(model, clouds, ["a", "b"])
    assert model.training  # mode restored
    for cloud, m in zip(clouds, maps):
        # Oracle: the stride-2 voxels are the cells of 2 x 0.01 holding a point; a centre sits
        # in the middle of its cell.
        cells = np.unique(np.floor(cloud / 0.02).astype(np.int64), axis=0)
        got = np.floor(m.centres / 0.02).astype(np.int64)
        assert len(got) == len(cells)
        np.testing.assert_array_equal(np.unique(got, axis=0), cells)
        np.testing.assert_allclose(m.centres, (got + 0.5) * 0.02, atol=1e-9)
        # Softmax over branches, averaged over channels, still sums to 1 per voxel.
        np.testing.assert_allclose(m.mean_weights.sum(1), 1.0, atol=1e-5)
        np.testing.assert_array_equal(m.dominant, np.argmax(m.mean_weights, 1))
        assert m.shares.sum() == pytest.approx(1.0)
    # A cloud's map does not depend on its neighbours in the list.
    alone = arf_maps(model, clouds[1:], ["b"])[0]
    np.testing.assert_array_equal(alone.dominant, maps[1].dominant)


def test_a_model_forced_to_one_branch_shows_it(mini_root):
    model = tiny_model()
    c = model.config.channels
    with torch.no_grad():
        # The fusion logits are phi's BN outputs viewed (N, branches, C): channel b * C + k.
        model.arf.phi[1].module.bias[3 * c : 4 * c] += 100.0
    (m,) = arf_maps(model, _clouds(mini_root, 1))
    assert (m.dominant == 3).all()
    np.testing.assert_allclose(m.shares, [0, 0, 0, 1, 0])


def _map(dominant_branch_index: int, n: int = 400) -> ArfMap:
    rng = np.random.default_rng(0)
    centres = rng.uniform(-0.9, 0.9, (n, 3)) * [1, 1, 0.3]
    w = np.full((n, 5), 0.1)
    w[:, dominant_branch_index] = 0.6
    names = branch_names(TransLoc3DConfig())
    return ArfMap("hand", centres, w, np.full(n, dominant_branch_index), names)


def test_points_take_their_branch_colour(tmp_path):
    b1, b3 = hex_rgb(BRANCH_COLOURS[1]), hex_rgb(BRANCH_COLOURS[3])
    only3 = read_rgb(draw_arf([_map(3)], tmp_path / "b3.png"))
    only1 = read_rgb(draw_arf([_map(1)], tmp_path / "b1.png"))
    # Points and the bar in the branch's colour; the other colour appears in the legend only.
    assert count_colour(only3, b3) > 5 * count_colour(only3, b1)
    assert count_colour(only1, b1) > 5 * count_colour(only1, b3)
    assert png_size(tmp_path / "b3.png") == (1400, 470)  # 14 x (3.6 + 1.1) in at 100 dpi


def test_draw_arf_refuses(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        draw_arf([], tmp_path / "x.png")
    other = _map(1)
    other.branch_names = other.branch_names[:3]
    with pytest.raises(ValueError, match="same branches"):
        draw_arf([_map(1), other], tmp_path / "x.png")


def test_cli_show_arf_files_and_dataset(mini_root, checkpoints, tmp_path, viz_main, capsys):
    sets = build_test_sets(mini_root, "synthetic")
    files = [str(mini_root / f) for f in sets.db_files[0][:2]]
    out = tmp_path / "arf.png"
    rc = viz_main(
        ["show", "arf", *files, "--checkpoint", str(checkpoints["tiny"]), "--out", str(out)]
    )
    assert rc == 0, capsys.readouterr().err
    assert png_size(out) == (1400, 830)  # 2 rows: 3.6 * 2 + 1.1 in
    out = tmp_path / "arf_ds.png"
    rc = viz_main(
        [
            "show",
            "arf",
            "--checkpoint",
            str(checkpoints["tiny"]),
            "--root",
            str(mini_root),
            "--dataset",
            "synthetic",
            "--queries",
            "3",
            "--out",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert png_size(out) == (1400, 1190)


@pytest.mark.parametrize(
    "which, extra, message",
    [
        ("mink", ["FILE"], "'minkloc3d' has no ARF module"),
        ("no_rw", ["FILE"], "reweighting: false"),
        ("tiny", ["missing.bin"], "missing.bin: point cloud not found"),
        ("tiny", [], "give .bin FILEs, or --root and --dataset"),
        ("tiny", ["FILE", "--root", "ROOT", "--dataset", "synthetic"], "not both"),
        ("tiny", ["--root", "ROOT", "--dataset", "nope"], "unknown test set 'nope'"),
    ],
)
def test_cli_show_arf_refusals(
    mini_root, checkpoints, tmp_path, viz_main, capsys, which, extra, message
):
    import re

    sets = build_test_sets(mini_root, "synthetic")
    subst = {
        "FILE": str(mini_root / sets.db_files[0][0]),
        "ROOT": str(mini_root),
        "missing.bin": str(tmp_path / "missing.bin"),
    }
    argv = [
        "show",
        "arf",
        *[subst.get(a, a) for a in extra],
        "--checkpoint",
        str(checkpoints[which]),
        "--out",
        str(tmp_path / "a.png"),
    ]
    assert viz_main(argv) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "a.png").exists()
