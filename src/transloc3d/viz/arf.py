"""Which receptive field the ARF module chooses at each voxel: TransLoc3D's point-wise branch
weights drawn as coloured points (top and side views) with each branch's share of the voxels.

The ARF fuses its branches with softmax weights per voxel and channel, (N, branches, C). A voxel's
dominant branch is the argmax over branches of the weights averaged over channels; ties go to the
lower branch (the smaller receptive field).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from transloc3d.errors import InputError, MissingFileError
from transloc3d.viz.figure import new_figure, save_png

#: One colour per branch (up to 6), from small to large receptive field: matplotlib's tab10,
#: whose first six stay apart on white and in small markers.
BRANCH_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def branch_names(config) -> list[str]:
    """A label per ARF branch of a TransLoc3D config: its convolutions and receptive field,
    e.g. ``"b3: 1³+5³+3³ (RF 7)"``; dilated convolutions are marked ``d2``..."""
    from transloc3d.modules.arf import branch_layers

    names = []
    for i in range(config.branches):
        layers = branch_layers(i, config.dilated)
        rf = 1 + sum((k - 1) * d for k, d in layers)
        convs = "+".join(f"{k}³" + (f" d{d}" if d > 1 else "") for k, d in layers)
        names.append(f"b{i}: {convs or 'identity'} (RF {rf})")
    return names


def check_arf_model(model) -> None:
    """Refuse a model whose ARF branch weights cannot be shown, saying why."""
    config = getattr(model, "config", None)
    name = getattr(config, "name", type(model).__name__)
    if name != "transloc3d" or not hasattr(model, "arf"):
        raise InputError(
            f"model {name!r} has no ARF module: branch weights exist only in TransLoc3D"
        )
    if model.arf is None:
        raise InputError("this TransLoc3D has no ARF module (arf: false in its config)")
    if model.arf.phi is None:
        raise InputError(
            "this TransLoc3D's ARF has no point-wise branch weights (reweighting: false in its "
            "config: the branches are concatenated and fused by a 1³ convolution)"
        )


def dominant_branch(weights: torch.Tensor | np.ndarray) -> np.ndarray:
    """(N,) index of the branch with the largest channel-mean weight, from (N, branches, C)
    weights; ties go to the lower index."""
    w = torch.as_tensor(weights)
    if w.dim() != 3 or w.shape[1] < 1 or w.shape[2] < 1:
        raise InputError(f"ARF weights must be (N, branches, C), got {tuple(w.shape)}")
    # numpy's argmax documents the first maximum on ties (torch's documents no rule).
    return np.argmax(w.detach().cpu().double().mean(2).numpy(), axis=1).astype(np.int64)


def branch_shares(dominant: np.ndarray, branches: int) -> np.ndarray:
    """(branches,) share of the voxels each branch dominates (sums to 1)."""
    d = np.asarray(dominant)
    if d.size == 0:
        raise InputError("no voxels: the share of each branch is undefined")
    if d.min() < 0 or d.max() >= branches:
        raise InputError(
            f"branch indices must lie in [0, {branches - 1}], got {d.min()}..{d.max()}"
        )
    return np.bincount(d, minlength=branches) / d.size


@dataclass
class ArfMap:
    """The ARF weights of one cloud: voxel centres and per-voxel branch statistics."""

    label: str
    #: (n, 3) voxel centres in the cloud's units ([-1, 1] for a submap).
    centres: np.ndarray
    #: (n, branches) weights averaged over channels.
    mean_weights: np.ndarray
    #: (n,) dominant branch of each voxel.
    dominant: np.ndarray
    branch_names: list[str]

    @property
    def shares(self) -> np.ndarray:
        return branch_shares(self.dominant, len(self.branch_names))


def arf_maps(
    model, clouds: Sequence[torch.Tensor | np.ndarray], labels: Sequence[str] | None = None
) -> list[ArfMap]:
    """Run ``model`` (TransLoc3D with ARF reweighting) on each (n, 3) cloud, in eval mode and
    without gradients, and return each cloud's :class:`ArfMap`."""
    from transloc3d.sparse import collate

    check_arf_model(model)
    clouds = [torch.as_tensor(np.asarray(c)) for c in clouds]
    if not clouds:
        raise InputError("arf_maps needs at least one cloud")
    labels = list(labels) if labels is not None else [f"cloud {i}" for i in range(len(clouds))]
    if len(labels) != len(clouds):
        raise InputError(f"{len(clouds)} clouds but {len(labels)} labels")
    names = branch_names(model.config)
    voxel = model.config.voxel_size
    was_training = model.training
    model.eval()
    out = []
    try:
        with torch.no_grad():
            # One cloud at a time: return_aux runs unchunked, so memory stays one cloud's.
            for cloud, label in zip(clouds, labels):
                x, _ = collate([cloud.to(model.device, model.dtype)], voxel)
                _, aux = model(x, return_aux=True)
                weights, feats = aux["arf_weights"], aux["arf_features"]
                rows = feats.coords[:, 0] == 0
                coords = feats.coords[rows, 1:].double().cpu().numpy()
                w = weights[rows].cpu()
                out.append(
                    ArfMap(
                        label,
                        (coords + feats.stride / 2.0) * voxel,
                        w.double().mean(2).numpy(),
                        dominant_branch(w),
                        names,
                    )
                )
    finally:
        model.train(was_training)
    return out


def draw_arf(maps: Sequence[ArfMap], path: str | os.PathLike, title: str | None = None) -> Path:
    """One row per cloud: top view (x-y) and side view (x-z) of its voxels coloured by dominant
    branch, and a bar chart of each branch's share; returns the PNG path written."""
    maps = list(maps)
    if not maps:
        raise InputError("draw_arf needs at least one ArfMap")
    names = maps[0].branch_names
    if any(m.branch_names != names for m in maps):
        raise InputError("all clouds must come from the same ARF (same branches)")
    b = len(names)
    colours = [BRANCH_COLOURS[i % len(BRANCH_COLOURS)] for i in range(b)]
    rows = len(maps)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    fig = new_figure(14.0, 3.6 * rows + 1.1)
    grid = fig.add_gridspec(rows, 3, width_ratios=[1.0, 1.7, 0.95])
    for r, m in enumerate(maps):
        c = np.asarray(colours)[m.dominant]
        shares = m.shares
        top = fig.add_subplot(grid[r, 0])
        order = np.argsort(m.centres[:, 2])  # higher voxels drawn over lower ones
        top.scatter(m.centres[order, 0], m.centres[order, 1], c=c[order], s=7.0, marker="s", lw=0)
        top.set_aspect("equal")
        top.set_xlim(-1.05, 1.05)
        top.set_ylim(-1.05, 1.05)
        top.set_xlabel("x")
        top.set_ylabel("y")
        top.set_title(f"{m.label}\ntop view, {len(m.dominant)} voxels", fontsize=10)

        side = fig.add_subplot(grid[r, 1])
        order = np.argsort(-m.centres[:, 1])  # nearer (smaller y) voxels drawn last
        side.scatter(m.centres[order, 0], m.centres[order, 2], c=c[order], s=7.0, marker="s", lw=0)
        side.set_aspect("equal")
        side.set_xlim(-1.05, 1.05)
        z0, z1 = m.centres[:, 2].min(), m.centres[:, 2].max()
        pad = max(0.05, 0.08 * (z1 - z0))
        side.set_ylim(z0 - pad, z1 + pad)
        side.set_xlabel("x")
        side.set_ylabel("z")
        side.set_title("side view (x-z), seen from -y", fontsize=10)

        bar = fig.add_subplot(grid[r, 2])
        ys = np.arange(b)
        means = m.mean_weights.mean(0)
        bar.barh(ys, 100 * shares, color=colours, edgecolor="black", lw=0.6)
        bar.scatter(
            100 * means,
            ys,
            marker="|",
            s=220,
            c="black",
            lw=2,
            zorder=3,
        )
        for y, s, w in zip(ys, shares, means):
            # Right of both the bar and the tick, so the number never sits under the tick.
            bar.text(100 * max(s, w) + 1.5, y, f"{100 * s:.0f} %", va="center", fontsize=9)
        bar.set_yticks(ys, [n.split(":")[0] for n in names])
        bar.invert_yaxis()
        bar.set_xlim(0, max(100 * max(shares.max(), means.max()) * 1.25, 30))
        bar.set_xlabel("%")
        bar.set_title("voxels each branch dominates", fontsize=10)
        if r == 0:
            keys = [
                Patch(fc="#dddddd", ec="black", lw=0.6, label="voxels dominated"),
                Line2D([], [], ls="none", marker="|", ms=12, mew=2, c="black", label="mean weight"),
            ]
            bar.legend(handles=keys, loc="lower right", fontsize=8, framealpha=0.9)
        bar.grid(True, axis="x", alpha=0.3)

    handles = [
        Line2D([], [], ls="none", marker="o", ms=9, mfc=col, mec="none", label=name)
        for col, name in zip(colours, names)
    ]
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncol=min(b, 6),
        fontsize=10,
        title="dominant branch at each voxel (argmax over branches of the channel-mean weight)",
        title_fontsize=10,
        frameon=False,
    )
    fig.suptitle(title or "ARF point-wise branch weights", fontsize=13)
    return save_png(fig, path)


def pick_test_queries(root, dataset: str, count: int, seed: int = 0) -> list[str]:
    """``count`` query files of test set ``dataset``, drawn over all its runs (seeded)."""
    from transloc3d.data.benchmark.protocol import build_test_sets

    if count < 1:
        raise InputError(f"--queries must be positive, got {count}")
    sets = build_test_sets(root, dataset)
    files = [f for r in range(len(sets.run_names)) for f in sets.query_files(r)]
    if not files:
        raise InputError(f"test set {dataset!r} under {root} has no queries")
    picks = np.random.default_rng(seed).choice(
        len(files), size=min(count, len(files)), replace=False
    )
    return [files[i] for i in sorted(picks)]


def show_arf(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    files: Sequence[str | os.PathLike] = (),
    root: str | os.PathLike | None = None,
    dataset: str | None = None,
    queries: int = 3,
    seed: int = 0,
    device: str = "cpu",
) -> Path:
    """The ARF picture of a checkpoint, for the given .bin ``files`` or for ``queries`` seeded
    queries of test set ``dataset`` under ``root``."""
    from transloc3d.data.benchmark.files import read_bin
    from transloc3d.models.checkpoint import load_model
    from transloc3d.viz.figure import check_png_path

    check_png_path(out)
    if bool(files) == (root is not None):
        raise InputError("give either .bin files or a benchmark root and dataset, not both")
    if root is not None and not dataset:
        raise InputError("a benchmark root needs a dataset (test set) name")
    model = load_model(checkpoint, device)
    check_arf_model(model)
    if root is not None:
        rel = pick_test_queries(root, dataset, queries, seed)
        paths = [Path(root) / f for f in rel]
        labels = [f"{Path(f).parts[-3]} {Path(f).stem}" for f in rel]
    else:
        paths = [Path(f) for f in files]
        for p in paths:
            if not p.is_file():
                raise MissingFileError(f"{p}: point cloud not found")
        labels = [p.name for p in paths]
    clouds = [read_bin(p) for p in paths]
    maps = arf_maps(model, clouds, labels)
    ckpt = Path(checkpoint)
    where = f"{dataset} queries" if root is not None else f"{len(paths)} cloud(s)"
    title = f"ARF branch weights of {ckpt.parent.name}/{ckpt.name} ({where})"
    return draw_arf(maps, out, title)
