"""Recall@N and precision-recall pictures: PNG size, one line per label, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from tests.viz.helpers import count_colour, hex_rgb, png_size, read_rgb
from transloc3d.viz.curves import f1_max_point, plot_precision_recall, plot_recall_curves

EXPECTED = (700, 500)  # FIGSIZE (7 x 5 in) at 100 dpi


def _recall(start, n=25):
    return np.minimum(100.0, start + np.log1p(np.arange(n)) * 8.0)


def test_recall_curves_png_size_and_one_colour_per_label(tmp_path):
    out = plot_recall_curves(
        {"TransLoc3D (trained)": _recall(60.0), "TransLoc3D (random)": _recall(5.0)},
        tmp_path / "sub" / "recall.png",
        title="Recall@N, synthetic mini",
    )
    assert out == tmp_path / "sub" / "recall.png"
    assert png_size(out) == EXPECTED
    px = read_rgb(out)
    # Each label's line is drawn in its own colour; a third colour is not used.
    assert count_colour(px, hex_rgb("C0")) > 200
    assert count_colour(px, hex_rgb("C1")) > 200
    assert count_colour(px, hex_rgb("C2")) == 0
    assert not list(out.parent.glob(".*.tmp")), "temporary file left behind"


def test_recall_curves_put_higher_recall_higher(tmp_path):
    # Two flat curves: the 80 % one (C1) must sit above the 20 % one (C0). Medians of the line
    # pixels' rows ignore the few legend swatches.
    out = plot_recall_curves(
        {"low": np.full(25, 20.0), "high": np.full(25, 80.0)}, tmp_path / "f.png"
    )
    px = read_rgb(out)
    rows = []
    for colour in ("C0", "C1"):
        diff = np.abs(px.astype(int) - np.asarray(hex_rgb(colour))).max(axis=2)
        rows.append(np.median(np.nonzero(diff <= 12)[0]))
    assert rows[1] < rows[0] - 100  # image rows grow downwards


@pytest.mark.parametrize(
    "curves, message",
    [
        ({}, "non-empty dict"),
        ({"a": np.array([])}, "non-empty 1-D"),
        ({"a": np.ones((2, 3))}, "non-empty 1-D"),
        ({"a": np.array([10.0, np.nan])}, "non-finite"),
        ({"a": np.array([10.0, 120.0])}, r"\[0, 100\]"),
        ({"a": np.array([50.0, 40.0])}, "Recall@1 = 50 > Recall@2 = 40"),
        ({"": np.array([1.0])}, "non-empty strings"),
    ],
)
def test_recall_curves_refuse_bad_input(tmp_path, curves, message):
    out = tmp_path / "r.png"
    with pytest.raises(ValueError, match=message):
        plot_recall_curves(curves, out)
    assert not out.exists()


def test_bad_output_paths_are_named(tmp_path):
    curve = {"a": np.array([10.0, 20.0])}
    with pytest.raises(ValueError, match=r"r\.jpg.*\.png"):
        plot_recall_curves(curve, tmp_path / "r.jpg")
    (tmp_path / "d.png").mkdir()
    with pytest.raises(ValueError, match=r"d\.png: is a folder"):
        plot_recall_curves(curve, tmp_path / "d.png")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="afile is a file"):
        plot_recall_curves(curve, tmp_path / "afile" / "r.png")


def test_f1_max_point_by_hand():
    recall = np.array([0.0, 0.2, 0.5, 0.8, 1.0])
    precision = np.array([1.0, 1.0, 0.9, 0.5, 0.2])
    # F1 by hand: 0, 1/3, 0.642857, 0.615385, 0.333333 -> index 2.
    m = f1_max_point(recall, precision)
    assert m["index"] == 2
    assert m["f1"] == pytest.approx(2 * 0.9 * 0.5 / 1.4)
    assert (m["recall"], m["precision"]) == (0.5, 0.9)
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        f1_max_point([0.1, 0.2], [0.5])


def test_precision_recall_with_marks(tmp_path):
    r = np.linspace(0.0, 1.0, 50)
    curves = {"trained": (r, 1.0 - 0.6 * r**2), "random": (r, 0.5 - 0.3 * r)}
    marks = {k: f1_max_point(*v) for k, v in curves.items()}
    out = plot_precision_recall(curves, tmp_path / "pr.png", title="PR", marks=marks)
    assert png_size(out) == EXPECTED
    px = read_rgb(out)
    assert count_colour(px, hex_rgb("C0")) > 200 and count_colour(px, hex_rgb("C1")) > 200
    # Marks add filled markers in the curve's colour: more of it than the bare lines.
    bare = read_rgb(plot_precision_recall(curves, tmp_path / "bare.png"))
    assert count_colour(px, hex_rgb("C0")) > count_colour(bare, hex_rgb("C0")) + 30


@pytest.mark.parametrize(
    "curves, marks, message",
    [
        ({}, None, "non-empty dict"),
        ({"a": (np.ones(3), np.ones(4))}, None, "recall has 3 values but precision has 4"),
        ({"a": np.ones(3)}, None, r"\(recall, precision\) pair"),
        ({"a": (np.array([0.5, 1.5]), np.ones(2))}, None, r"recall must lie in \[0, 1\]"),
        ({"a": (np.ones(2), np.ones(2))}, {"b": {"recall": 0.1, "precision": 0.1}}, "'b'"),
        ({"a": (np.ones(2), np.ones(2))}, {"a": {"recall": 0.1}}, "'recall' and 'precision'"),
        ({"a": (np.ones(2), np.ones(2))}, {"a": {"recall": 2, "precision": 0}}, "not in"),
    ],
)
def test_precision_recall_refuses_bad_input(tmp_path, curves, marks, message):
    with pytest.raises(ValueError, match=message):
        plot_precision_recall(curves, tmp_path / "pr.png", marks=marks)
    assert not (tmp_path / "pr.png").exists()
