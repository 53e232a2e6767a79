"""Recall@N and precision-recall curves of several models in one picture, as the paper's figures.

Each function takes label -> curve, checks every curve before drawing anything, and writes one PNG
atomically (Agg, no display). The figure is ``FIGSIZE`` inches at ``figure.DPI``, so the PNG is
always 700 x 500 pixels.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError
from transloc3d.viz.figure import check_labels, line_style, new_figure, save_png

FIGSIZE = (7.0, 5.0)


def _as_curve(values, label: str, name: str, low: float, high: float) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise InputError(f"{label!r}: {name} must be a non-empty 1-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{label!r}: {name} has non-finite values")
    if arr.min() < low or arr.max() > high:
        raise InputError(
            f"{label!r}: {name} must lie in [{low:g}, {high:g}], got [{arr.min():g}, {arr.max():g}]"
        )
    return arr


def plot_recall_curves(
    curves: dict[str, np.ndarray], path: str | os.PathLike, title: str | None = None
) -> Path:
    """Draw Recall@N (percent, N = 1..len) of each label as one line into the PNG ``path``.

    A curve must be 1-D, in [0, 100] (percent, as ``RecallResult.recall_at_n``) and
    non-decreasing (Recall@N counts more retrievals as N grows). Returns the path written.
    """
    check_labels(curves, "recall curves")
    checked = {}
    for label, values in curves.items():
        arr = _as_curve(values, label, "Recall@N", 0.0, 100.0)
        if np.any(np.diff(arr) < -1e-9):
            n = int(np.argmax(np.diff(arr) < -1e-9)) + 1
            raise InputError(
                f"{label!r}: Recall@N must not decrease with N, but Recall@{n} = {arr[n - 1]:g} "
                f"> Recall@{n + 1} = {arr[n]:g} (shares in [0, 1] instead of percent?)"
            )
        checked[label] = arr
    n_max = max(len(a) for a in checked.values())

    fig = new_figure(*FIGSIZE)
    ax = fig.add_subplot()
    for i, (label, arr) in enumerate(checked.items()):
        n = np.arange(1, len(arr) + 1)
        # About a dozen markers per line whatever its length, so they mark without cluttering.
        every = max(1, len(arr) // 12)
        ax.plot(
            n,
            arr,
            lw=2.0,
            ms=5,
            markevery=every,
            label=f"{label} ({arr[0]:.1f} % @1)",
            **line_style(i),
        )
    ax.set_xlim(0.5, n_max + 0.5)
    ax.set_xticks(_n_ticks(n_max))
    top = max(a.max() for a in checked.values())
    low = min(a.min() for a in checked.values())
    ax.set_ylim(max(0.0, low - 5.0), min(100.0, top + 5.0) if top < 95.0 else 101.0)
    ax.set_xlabel("N (number of top database candidates)")
    ax.set_ylabel("Recall @N (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=9, framealpha=0.9)
    ax.set_title(title or "Recall @N")
    return save_png(fig, path)


def _n_ticks(n_max: int) -> list[int]:
    if n_max <= 10:
        return list(range(1, n_max + 1))
    step = 5 if n_max <= 50 else 10 * int(np.ceil(n_max / 100))
    return [1, *range(step, n_max + 1, step)]


def f1_max_point(recall, precision) -> dict:
    """The point of a precision-recall curve with the highest F1 = 2PR / (P + R).

    Returns {"recall", "precision", "f1", "index"}; ties go to the first such point.
    """
    r = np.asarray(recall, dtype=float)
    p = np.asarray(precision, dtype=float)
    if r.shape != p.shape or r.ndim != 1 or r.size == 0:
        raise InputError(f"recall {r.shape} and precision {p.shape} must be equal 1-D shapes")
    denom = p + r
    f1 = np.divide(2 * p * r, denom, out=np.zeros_like(denom), where=denom > 0)
    i = int(np.argmax(f1))
    return {"recall": float(r[i]), "precision": float(p[i]), "f1": float(f1[i]), "index": i}


def plot_precision_recall(
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    path: str | os.PathLike,
    title: str | None = None,
    marks: dict[str, dict] | None = None,
) -> Path:
    """Draw label -> (recall, precision) curves, both in [0, 1], into the PNG ``path``.

    ``marks`` optionally maps a label to a point to mark on its curve, a dict with "recall" and
    "precision" (e.g. :func:`f1_max_point`); its "f1", when given, is printed in the legend.
    Returns the path written.
    """
    check_labels(curves, "precision-recall curves")
    checked = {}
    for label, pair in curves.items():
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise InputError(f"{label!r}: expected a (recall, precision) pair of arrays")
        r = _as_curve(pair[0], label, "recall", 0.0, 1.0)
        p = _as_curve(pair[1], label, "precision", 0.0, 1.0)
        if r.shape != p.shape:
            raise InputError(f"{label!r}: recall has {r.size} values but precision has {p.size}")
        checked[label] = (r, p)
    marks = dict(marks or {})
    for label, mark in marks.items():
        if label not in checked:
            raise InputError(f"marks: {label!r} is not one of the curves {sorted(checked)}")
        if not isinstance(mark, dict) or "recall" not in mark or "precision" not in mark:
            raise InputError(f"marks[{label!r}]: expected a dict with 'recall' and 'precision'")
        for key in ("recall", "precision"):
            v = mark[key]
            if not np.isfinite(v) or not 0.0 <= v <= 1.0:
                raise InputError(f"marks[{label!r}][{key!r}] = {v!r} is not in [0, 1]")

    fig = new_figure(*FIGSIZE)
    ax = fig.add_subplot()
    for i, (label, (r, p)) in enumerate(checked.items()):
        style = line_style(i)
        ax.plot(r, p, lw=2.0, color=style["color"], linestyle=style["linestyle"], label=label)
        if label in marks:
            m = marks[label]
            text = f"{label}: max F1 {m['f1']:.3f}" if "f1" in m else f"{label}: marked point"
            ax.plot(
                m["recall"],
                m["precision"],
                marker=style["marker"],
                ms=10,
                ls="none",
                mfc=style["color"],
                mec="black",
                mew=1.2,
                zorder=5,
                label=text,
            )
    ax.set_xlim(0.0, 1.02)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=9, framealpha=0.9)
    ax.set_title(title or "Precision-recall")
    return save_png(fig, path)
