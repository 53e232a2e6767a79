"""A picture of a synthetic benchmark: the city map, every run's trajectory, the test regions and
a few submaps as the network sees them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from transloc3d.data.benchmark.files import load_benchmark, read_bin
from transloc3d.data.benchmark.layout import dataset_protocol
from transloc3d.data.synth.city import build_city
from transloc3d.data.synth.generate import load_synth_config
from transloc3d.utils.io import atomic_path

KIND_COLOURS = {
    "shed": "#c9a66b",
    "house": "#d98c5f",
    "block": "#8c8c8c",
    "tower": "#4d4d66",
    "wall": "#6b4f2a",
}


def draw_preview(root: str | os.PathLike, png: str | os.PathLike, dataset: str = "synthetic"):
    """Draw the map, trajectories, regions and four test submaps of run 0 into ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Rectangle

    root = Path(root)
    cfg = load_synth_config(root / dataset)
    city = build_city(cfg.city, cfg.seed)
    bench = load_benchmark(root, dataset)
    proto = dataset_protocol(root, dataset)
    n0, e0 = cfg.city.northing0, cfg.city.easting0

    fig = plt.figure(figsize=(14, 10.5))
    grid = fig.add_gridspec(2, 4, height_ratios=[2.3, 1.0], hspace=0.25, wspace=0.3)
    ax = fig.add_subplot(grid[0, :])
    for kind, corners in city.footprints:
        ax.add_patch(Polygon(corners, closed=True, fc=KIND_COLOURS[kind], ec="none", alpha=0.9))
    trees = np.array([t[:2] for t in city.trees]).reshape(-1, 2)
    poles = np.array([p[:2] for p in city.poles]).reshape(-1, 2)
    slots = np.array([p[:2] for p in city.parking]).reshape(-1, 2)
    ax.scatter(trees[:, 0], trees[:, 1], s=14, c="#3a8f3a", alpha=0.7, label="trees")
    ax.scatter(poles[:, 0], poles[:, 1], s=3, c="k", label="poles")
    ax.scatter(
        slots[:, 0], slots[:, 1], s=3, c="#3366cc", marker="s", alpha=0.4, label="parking slots"
    )
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    for k, run in enumerate(bench.runs):
        p = run.train.positions
        ax.plot(
            p[:, 1] - e0, p[:, 0] - n0, ".-", ms=3, lw=0.8, color=colours[k % 10], label=run.name
        )
    for r in proto.tests[0].regions if proto and proto.tests else ():
        ax.add_patch(
            Rectangle(
                (r.easting - e0 - r.half_width, r.northing - n0 - r.half_width),
                2 * r.half_width,
                2 * r.half_width,
                fill=False,
                ls="--",
                lw=1.5,
                ec="crimson",
            )
        )
    run0 = bench.runs[0].test
    picks = np.linspace(0, len(run0) - 1, 4).round().astype(int)
    for j, i in enumerate(picks):
        n, e = run0.positions[i]
        ax.annotate(
            str(j + 1),
            (e - e0, n - n0),
            fontsize=13,
            weight="bold",
            color="crimson",
            xytext=(6, 6),
            textcoords="offset points",
        )
    ax.set_aspect("equal")
    ax.set_xlabel(f"easting - {e0:.0f} (m)")
    ax.set_ylabel(f"northing - {n0:.0f} (m)")
    ax.set_title(
        f"synthetic city (seed {cfg.seed}): {len(bench.runs)} runs, {cfg.sensor.kind} LiDAR; "
        "dashed: test regions; buildings shaded by type (shed/house/block/tower/wall)"
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    for j, i in enumerate(picks):
        sub = fig.add_subplot(grid[1, j])
        pts = read_bin(root / run0.files()[i])
        order = np.argsort(pts[:, 2])
        sub.scatter(pts[order, 0], pts[order, 1], c=pts[order, 2], s=1.2, cmap="viridis")
        sub.set_aspect("equal")
        sub.set_xlim(-1, 1)
        sub.set_ylim(-1, 1)
        sub.set_title(
            f"{j + 1}: {run0.run} test submap {i}\n4096 pts, top view, colour = z", fontsize=9
        )
        sub.tick_params(labelsize=7)
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
