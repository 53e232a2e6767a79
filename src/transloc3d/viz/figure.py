"""Figures drawn off-screen (Agg) and written atomically, shared by the viz pictures."""

from __future__ import annotations

import os
from pathlib import Path

from transloc3d.errors import InputError
from transloc3d.utils.io import atomic_path

#: Pixels per inch of every PNG this package writes.
DPI = 100

# Line styles cycle with the colours so that curves stay apart in greyscale print.
_STYLES = ("-", "--", "-.", ":")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def line_style(i: int) -> dict:
    """Colour, line style and marker of the ``i``-th line of a picture (all three differ
    between neighbours, so lines stay apart in greyscale)."""
    return {
        "color": f"C{i % 10}",
        "linestyle": _STYLES[i % len(_STYLES)],
        "marker": _MARKERS[i % len(_MARKERS)],
    }


def check_labels(curves: dict, what: str) -> None:
    """Refuse anything but a non-empty dict keyed by non-empty strings (the lines' labels)."""
    if not isinstance(curves, dict) or not curves:
        raise InputError(f"{what}: expected a non-empty dict of label -> curve")
    for label in curves:
        if not isinstance(label, str) or not label.strip():
            raise InputError(f"{what}: labels must be non-empty strings, got {label!r}")


def check_png_path(path: str | os.PathLike) -> Path:
    """``path`` as a Path, refused unless it names a .png file that could be written."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise InputError(f"output {out}: expected a .png file name")
    if out.is_dir():
        raise InputError(f"output {out}: is a folder, expected a .png file name")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"output {out}: {parent} is a file, not a folder")
            break
    return out


def new_figure(width: float, height: float):
    """A matplotlib Figure on an Agg canvas (no pyplot, so no display and no global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` to ``path`` as PNG atomically (the figure's own size, no tight cropping, so
    the pixel size is width x height x DPI); returns the path."""
    out = check_png_path(path)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return out
