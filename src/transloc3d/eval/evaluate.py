"""Evaluation of checkpoints under the PointNetVLAD protocol, with a descriptor cache.

``evaluate_checkpoints(checkpoints, root, datasets)`` embeds every database submap of each test
set once per checkpoint, scores every ordered pair of different runs with
:func:`~transloc3d.eval.metrics.evaluate_sets`, and returns an :class:`Evaluation` (per
checkpoint and test set: AR@1, AR@1%, Recall@1..25, per-pair figures).

Descriptors are cached under ``<root>/.transloc3d_cache/descriptors/`` in ``.npz`` files (no
pickle) named and checked by a key over the checkpoint's hash (config and weights), the test
set's protocol key (``EvalSets.key``: generator version, parameters, CSV bytes) and the size and
modification time of every submap file, so a changed checkpoint, protocol, CSV or submap is
recomputed, never read stale. Descriptors computed off the CPU (CUDA kernels differ from the
CPU's at float-rounding level) are keyed and named by that device kind as well, so a CPU
evaluation never reads a GPU's descriptors nor the reverse; CPU keys carry no device, as before.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transloc3d.data.benchmark.protocol import (
    CACHE_DIRNAME,
    EvalSets,
    build_test_sets,
    settings_for_root,
)
from transloc3d.errors import InputError, MissingFileError
from transloc3d.eval.descriptors import embed_files
from transloc3d.eval.metrics import N_MAX, PairRecall, evaluate_sets
from transloc3d.models.checkpoint import Checkpoint, read_checkpoint
from transloc3d.utils.io import atomic_path

#: Bump when the cache's content or key changes meaning.
CACHE_VERSION = "1"
EVAL_FORMAT = "transloc3d.eval"


@dataclass
class DatasetEvaluation:
    """One checkpoint on one test set; AR@1, AR@1% and Recall@N in percent (None if no pair
    counts a query)."""

    dataset: str
    protocol_key: str
    ar_1: float | None
    ar_1pct: float | None
    #: (N_MAX,) Recall@1..N_MAX in percent.
    recall_at_n: np.ndarray | None
    pairs: list[PairRecall]
    runs: list[str]
    #: Where the descriptors were cached, and whether they came from the cache.
    cache_path: Path | None = None
    from_cache: bool = False
    descriptor_seconds: float = 0.0

    @property
    def pairs_counted(self) -> int:
        return sum(1 for p in self.pairs if p.queries)

    def to_dict(self) -> dict:
        """JSON-ready figures: ``ar_1``, ``ar_1pct``, ``recall_at_n`` and per-pair rows."""
        return {
            "dataset": self.dataset,
            "protocol_key": self.protocol_key,
            "ar_1": self.ar_1,
            "ar_1pct": self.ar_1pct,
            "recall_at_n": None if self.recall_at_n is None else self.recall_at_n.tolist(),
            "runs": list(self.runs),
            "pairs_counted": self.pairs_counted,
            "pairs": [p.to_dict() for p in self.pairs],
            "from_cache": self.from_cache,
        }


@dataclass
class CheckpointEvaluation:
    """Every test set's figures for one checkpoint, with what identifies the checkpoint."""

    checkpoint: Path | None
    hash: str
    model_hash: str
    model_config: dict
    run_config: dict | None
    epoch: int
    step: int
    datasets: dict[str, DatasetEvaluation] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "checkpoint": None if self.checkpoint is None else str(self.checkpoint),
            "hash": self.hash,
            "model_hash": self.model_hash,
            "model_config": self.model_config,
            "run_config": self.run_config,
            "epoch": self.epoch,
            "step": self.step,
            "datasets": {name: d.to_dict() for name, d in self.datasets.items()},
        }


@dataclass
class Evaluation:
    """Several checkpoints on the same test sets of one benchmark root."""

    root: Path
    datasets: list[str]
    checkpoints: list[CheckpointEvaluation]

    def labels(self) -> list[str]:
        """A short distinct label per checkpoint: its file name, or more of its path."""
        paths = [c.checkpoint for c in self.checkpoints]
        names = [p.name if p is not None else c.hash[:12] for p, c in zip(paths, self.checkpoints)]
        if len(set(names)) == len(names):
            return names
        return [str(p) if p is not None else c.hash[:12] for p, c in zip(paths, self.checkpoints)]

    def recall_curves(self) -> dict[str, np.ndarray]:
        """Label -> Recall@1..25 (percent) for every checkpoint and test set that counted."""
        curves = {}
        multi = len(self.datasets) > 1
        for label, ck in zip(self.labels(), self.checkpoints, strict=True):
            for name in self.datasets:
                d = ck.datasets[name]
                if d.recall_at_n is not None:
                    curves[f"{label} / {name}" if multi else label] = d.recall_at_n
        return curves

    def table(self) -> str:
        """Rows: checkpoints; columns: test sets, each AR@1 and AR@1% (as the paper's tables)."""
        labels = self.labels()
        first = max([len("checkpoint"), *(len(s) for s in labels)])
        col = max([13, *(len(n) for n in self.datasets)])
        head1 = "checkpoint".ljust(first) + "".join(f"  {n:^{col}}" for n in self.datasets)
        sub = f"{'AR@1':>6} {'AR@1%':>6}".center(col)
        head2 = " " * first + "".join(f"  {sub}" for _ in self.datasets)
        lines = [head1, head2]
        for label, ck in zip(labels, self.checkpoints, strict=True):
            cells = []
            for name in self.datasets:
                d = ck.datasets[name]
                a1 = "-" if d.ar_1 is None else f"{d.ar_1:.1f}"
                a2 = "-" if d.ar_1pct is None else f"{d.ar_1pct:.1f}"
                cells.append(f"{a1:>6} {a2:>6}".center(col))
            lines.append(label.ljust(first) + "".join(f"  {c}" for c in cells))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "format": EVAL_FORMAT,
            "version": 1,
            "root": str(self.root),
            "datasets": list(self.datasets),
            "n_max": N_MAX,
            "checkpoints": [c.to_dict() for c in self.checkpoints],
        }


# --- descriptor cache -----------------------------------------------------------------------


def _files_fingerprint(root: Path, files: list[str]) -> str:
    # Size and mtime of every submap: hashing the contents of a whole benchmark (GBs) on every
    # run would cost more than embedding a small one; a rewritten file changes its mtime.
    h = hashlib.sha256()
    for f in files:
        try:
            st = os.stat(root / f)
        except FileNotFoundError:
            raise MissingFileError(
                f"{root / f}: submap listed by the test set is missing"
            ) from None
        h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def descriptor_cache_key(checkpoint_hash: str, sets: EvalSets, device: str = "cpu") -> str:
    """The key of a test set's descriptors for a checkpoint computed on a device kind
    (``"cpu"``, ``"cuda"``; see the module docstring)."""
    files = [f for run in sets.db_files for f in run]
    doc = {
        "version": CACHE_VERSION,
        "checkpoint": checkpoint_hash,
        "protocol": sets.key,
        "name": sets.name,
        "runs": sets.run_names,
        "files": _files_fingerprint(Path(sets.root), files),
    }
    if device != "cpu":  # CPU keys stay those of the caches written before devices were keyed
        doc["device"] = device
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def descriptor_cache_path(
    sets: EvalSets,
    checkpoint_hash: str,
    cache_dir: str | os.PathLike | None = None,
    device: str = "cpu",
) -> Path:
    """Where a test set's descriptors for a checkpoint, computed on a device kind, are cached."""
    base = Path(cache_dir) if cache_dir is not None else Path(sets.root) / CACHE_DIRNAME
    suffix = "" if device == "cpu" else f"-{device}"
    return base / "descriptors" / f"{sets.name}-{checkpoint_hash[:16]}-{sets.key[:16]}{suffix}.npz"


def _read_cache(path: Path, key: str, sets: EvalSets, size: int) -> list[np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            out = [z[f"run_{i}"] for i in range(len(sets.run_names))]
    except (OSError, ValueError, KeyError, EOFError):
        return None  # unreadable or partial: recompute (writes are atomic, so this is rare)
    for d, files in zip(out, sets.db_files, strict=True):
        if d.shape != (len(files), size) or not np.isfinite(d).all():
            return None
    return out


def _write_cache(path: Path, key: str, descriptors: list[np.ndarray]) -> None:
    arrays = {f"run_{i}": d for i, d in enumerate(descriptors)}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, key=np.array(key), **arrays)


def set_descriptors(
    model,
    sets: EvalSets,
    checkpoint_hash: str,
    *,
    batch_size: int = 16,
    progress: bool = False,
    use_cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> tuple[list[np.ndarray], Path | None, bool]:
    """Each run's database descriptors (``descriptors[r]`` is (len(sets.db_files[r]), D)),
    from the cache when its key matches; returns (descriptors, cache path, from cache)."""
    path = key = None
    if use_cache:
        device = next(model.parameters()).device.type
        key = descriptor_cache_key(checkpoint_hash, sets, device)
        path = descriptor_cache_path(sets, checkpoint_hash, cache_dir, device)
        cached = _read_cache(path, key, sets, model.descriptor_size)
        if cached is not None:
            return cached, path, True
    files = [f for run in sets.db_files for f in run]
    flat = embed_files(model, sets.root, files, batch_size, progress, desc=sets.name)
    bounds = np.cumsum([0] + [len(f) for f in sets.db_files])
    out = [flat[bounds[i] : bounds[i + 1]] for i in range(len(sets.db_files))]
    if use_cache:
        _write_cache(path, key, out)
    return out, path, False


# --- evaluation -----------------------------------------------------------------------------


def available_test_sets(root: str | os.PathLike) -> list[str]:
    """Names of the test sets that the datasets under ``root`` support."""
    return [t.name for t in settings_for_root(root)[1]]


def resolve_test_sets(root: str | os.PathLike, datasets: list[str] | None) -> list[str]:
    """The requested test sets (all available ones by default); unknown names raise."""
    available = available_test_sets(root)
    if not datasets:
        if not available:
            raise MissingFileError(
                f"{root}: no test set (no oxford/, inhouse_datasets/ or folder with protocol.json)"
            )
        return available
    unknown = [d for d in datasets if d not in available]
    if unknown:
        raise InputError(
            f"{root}: no test set {', '.join(map(repr, unknown))} "
            f"(available: {', '.join(available) or 'none'})"
        )
    return list(dict.fromkeys(datasets))


def evaluate_checkpoint(
    checkpoint: str | os.PathLike | Checkpoint,
    root: str | os.PathLike,
    datasets: list[str] | None = None,
    *,
    batch_size: int = 16,
    device: str = "cpu",
    progress: bool = False,
    use_cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    sets: dict[str, EvalSets] | None = None,
) -> CheckpointEvaluation:
    """One checkpoint on the test sets under ``root`` (all of them by default)."""
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else read_checkpoint(checkpoint)
    names = resolve_test_sets(root, datasets)
    model = ckpt.build_model(device)
    result = CheckpointEvaluation(
        ckpt.path,
        ckpt.hash,
        ckpt.model_hash,
        ckpt.model_config.to_dict(),
        ckpt.run_config,
        ckpt.epoch,
        ckpt.step,
    )
    sets = dict(sets or {})
    for name in names:
        if name not in sets:
            sets[name] = build_test_sets(root, name)
        s = sets[name]
        start = time.perf_counter()
        desc, path, hit = set_descriptors(
            model,
            s,
            ckpt.hash,
            batch_size=batch_size,
            progress=progress,
            use_cache=use_cache,
            cache_dir=cache_dir,
        )
        seconds = time.perf_counter() - start
        rec = evaluate_sets(s, desc)
        result.datasets[name] = DatasetEvaluation(
            name,
            s.key,
            rec.ar_1,
            rec.ar_1pct,
            rec.recall_at_n,
            rec.pairs,
            list(s.run_names),
            path,
            hit,
            seconds,
        )
    return result


def evaluate_checkpoints(
    checkpoints: list[str | os.PathLike | Checkpoint],
    root: str | os.PathLike,
    datasets: list[str] | None = None,
    **kwargs,
) -> Evaluation:
    """Several checkpoints on the same test sets (built once); see :func:`evaluate_checkpoint`."""
    if not checkpoints:
        raise InputError("evaluate_checkpoints needs at least one checkpoint")
    names = resolve_test_sets(root, datasets)
    # Read every checkpoint first so that a bad file fails before any descriptor is computed.
    ckpts = [c if isinstance(c, Checkpoint) else read_checkpoint(c) for c in checkpoints]
    sets = {name: build_test_sets(root, name) for name in names}
    results = [evaluate_checkpoint(c, root, names, sets=sets, **kwargs) for c in ckpts]
    return Evaluation(Path(root), names, results)
