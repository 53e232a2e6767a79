"""Loop closure on one sequence, under the protocol that LoGG3D-Net and OverlapTransformer use
on KITTI odometry.

Every scan is a query against the scans at least ``time_window_s`` older (earlier scans are not
candidates, so that the previous few seconds of driving do not count as a revisit); scans with
no such candidate are not queries. The top-1 candidate in descriptor space (Euclidean; equal
distances: the earlier scan) is the proposed loop. For a descriptor-distance threshold ``t``, a
query whose top-1 distance is at most ``t`` is a positive prediction:

- positive, top-1 within ``revisit_m`` of the query: true positive;
- positive, top-1 farther than ``not_revisit_m``: false positive;
- positive, top-1 in the band between: left out (neither);
- negative, some candidate within ``revisit_m`` (a true revisit exists): false negative;
- negative otherwise: true negative.

Precision = TP / (TP + FP) and recall = TP / (TP + FN), both 0 where TP = 0. The thresholds
swept are every distinct top-1 distance, so the curve is exact rather than sampled on a grid.
F1-max is the largest 2PR / (P + R); the recall at 100 % precision the largest recall among
thresholds with no false positive (0 when there is none). A sequence in which no query has a
true revisit has nothing to measure: the result says so (``measurable``) instead of an F1 of 0.

The frame of the submaps is the sequence's (``prepare-sequence --frame``): ``sensor``, each
scan in its own frame, is the peers' protocol; ``world`` hands the model each scan's true
heading. It is stated in the summary and the JSON.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError
from transloc3d.eval.metrics import exact_top_k


@dataclass(frozen=True)
class LoopClosureParams:
    """The protocol's parameters (defaults: LoGG3D-Net's and OverlapTransformer's on KITTI)."""

    time_window_s: float = 30.0
    revisit_m: float = 3.0
    not_revisit_m: float = 20.0

    def __post_init__(self) -> None:
        for name in ("time_window_s", "revisit_m", "not_revisit_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise InputError(f"loop closure: {name} = {v!r} must be a finite number >= 0")
        if self.not_revisit_m < self.revisit_m:
            raise InputError(
                f"loop closure: not_revisit_m ({self.not_revisit_m}) is below "
                f"revisit_m ({self.revisit_m})"
            )

    def describe(self) -> str:
        return (
            f"each scan against the scans >= {self.time_window_s:g} s older, top-1 by Euclidean "
            f"descriptor distance; true loop within {self.revisit_m:g} m, false beyond "
            f"{self.not_revisit_m:g} m ({self.revisit_m:g}-{self.not_revisit_m:g} m left out); "
            "thresholds: every distinct top-1 distance"
        )


@dataclass
class LoopClosureResult:
    """The precision-recall sweep of one sequence, and what each query matched."""

    params: LoopClosureParams
    scans: int
    #: Indices (time order) of the scans that are queries, their top-1 candidate, the
    #: descriptor distance to it, its distance in metres, and whether a true revisit exists.
    query_index: np.ndarray
    match_index: np.ndarray
    descriptor_distance: np.ndarray
    match_distance_m: np.ndarray
    is_revisit: np.ndarray
    #: Per threshold (ascending): counts and the curve.
    thresholds: np.ndarray
    true_positives: np.ndarray
    false_positives: np.ndarray
    false_negatives: np.ndarray
    true_negatives: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    f1_max: float
    #: Threshold, precision and recall at F1-max (None when no threshold gives a true positive).
    f1_threshold: float | None
    f1_precision: float
    f1_recall: float
    recall_at_100_precision: float
    sequence: str = ""
    checkpoint: str = ""
    checkpoint_hash: str = ""
    #: The submaps' frame convention (transloc3d.data.lidar.frames), or "" when the sequence
    #: does not record it.
    frame: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def queries(self) -> int:
        return len(self.query_index)

    @property
    def revisits(self) -> int:
        return int(self.is_revisit.sum())

    @property
    def measurable(self) -> bool:
        """Whether any query has a true revisit: without one, precision and recall are
        undefined and F1-max (0) measures nothing."""
        return self.revisits > 0

    def frame_line(self) -> str:
        """The frame of the submaps, as the summary's protocol line states it."""
        from transloc3d.data.lidar.frames import SENSOR, describe_frame

        if not self.frame:
            return "frame: not recorded (a sequence prepared before frames were recorded)"
        line = f"frame: {describe_frame(self.frame)}"
        if self.frame != SENSOR:
            line += (
                "; the model is handed each scan's true heading, unlike the published KITTI "
                "figures (sensor frame)"
            )
        return line

    def summary(self) -> str:
        """A few lines for the terminal, the protocol's parameters and frame included."""
        at = "-" if self.f1_threshold is None else f"{self.f1_threshold:.4g}"
        lines = [
            f"loop closure on {self.sequence or 'the sequence'}: {self.scans} scans, "
            f"{self.queries} queries, {self.revisits} true revisits",
            f"protocol: {self.params.describe()}; {self.frame_line()}",
        ]
        if not self.measurable:
            lines.append(
                f"nothing to measure: no query has a true revisit (a scan >= "
                f"{self.params.time_window_s:g} s older within {self.params.revisit_m:g} m), so "
                "precision, recall and F1-max are undefined"
            )
            return "\n".join(lines)
        lines += [
            f"F1-max {self.f1_max:.4f} at descriptor distance {at} "
            f"(precision {self.f1_precision:.4f}, recall {self.f1_recall:.4f})",
            f"recall at 100 % precision: {self.recall_at_100_precision:.4f}",
        ]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready: parameters, headline figures, the curve and the per-query matches."""
        return {
            "format": "transloc3d.loop_closure",
            "version": 1,
            "sequence": self.sequence,
            "checkpoint": self.checkpoint,
            "checkpoint_hash": self.checkpoint_hash,
            "protocol": {
                **asdict(self.params),
                "thresholds": "every distinct top-1 distance",
                "frame": self.frame or None,
            },
            "measurable": self.measurable,
            "scans": self.scans,
            "queries": self.queries,
            "revisits": self.revisits,
            "f1_max": self.f1_max,
            "f1_threshold": self.f1_threshold,
            "f1_precision": self.f1_precision,
            "f1_recall": self.f1_recall,
            "recall_at_100_precision": self.recall_at_100_precision,
            "curve": {
                "threshold": self.thresholds.tolist(),
                "precision": self.precision.tolist(),
                "recall": self.recall.tolist(),
                "tp": self.true_positives.tolist(),
                "fp": self.false_positives.tolist(),
                "fn": self.false_negatives.tolist(),
                "tn": self.true_negatives.tolist(),
            },
            "matches": {
                "query": self.query_index.tolist(),
                "match": self.match_index.tolist(),
                "descriptor_distance": self.descriptor_distance.tolist(),
                "match_distance_m": self.match_distance_m.tolist(),
                "is_revisit": self.is_revisit.astype(bool).tolist(),
            },
            **self.extra,
        }


def _revisits(pos: np.ndarray, prefix: np.ndarray, queries: np.ndarray, radius: float):
    """Whether any of the first prefix[i] positions lies within radius of query i."""
    out = np.zeros(len(queries), dtype=bool)
    step = max(1, 2_000_000 // max(1, len(pos)))
    cols = np.arange(len(pos))
    for s in range(0, len(queries), step):
        q = queries[s : s + step]
        d = np.sqrt(((pos[q][:, None, :] - pos[None, :, :]) ** 2).sum(-1))
        d[cols[None, :] >= prefix[q][:, None]] = np.inf
        out[s : s + step] = (d <= radius).any(1)
    return out


def loop_closure(
    descriptors: np.ndarray,
    timestamps_s: np.ndarray,
    positions: np.ndarray,
    params: LoopClosureParams | None = None,
) -> LoopClosureResult:
    """The loop-closure protocol (module docstring) on (n, D) descriptors, (n,) times in
    seconds and (n, 2 or 3) positions in metres, given in time order."""
    params = params or LoopClosureParams()
    desc = np.asarray(descriptors, dtype=np.float64)
    t = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    pos = np.asarray(positions, dtype=np.float64)
    n = len(desc)
    if desc.ndim != 2 or pos.ndim != 2 or len(t) != n or len(pos) != n:
        raise InputError(
            f"loop closure: descriptors {desc.shape}, times {t.shape} and positions {pos.shape} "
            "must describe the same scans"
        )
    for name, a in (("descriptors", desc), ("times", t), ("positions", pos)):
        if not np.isfinite(a).all():
            raise InputError(f"loop closure: {name} contain non-finite values")
    if np.any(np.diff(t) < 0):
        raise InputError("loop closure: scans must be given in time order")
    # Candidates of scan i: the scans at least time_window_s older; times are sorted, so they
    # are a prefix of the sequence.
    prefix = np.searchsorted(t, t - params.time_window_s, side="right")
    queries = np.flatnonzero(prefix > 0)
    if len(queries) == 0:
        span = float(t[-1] - t[0]) if n else 0.0
        raise InputError(
            f"loop closure: no scan has a scan at least {params.time_window_s:g} s older "
            f"({n} scans over {span:.1f} s)"
        )
    # Exact distances; equal ones rank the lower index, i.e. the earlier scan, first.
    top, top_d = exact_top_k(desc, desc[queries], 1, limit=prefix[queries])
    match, ddist = top[:, 0], top_d[:, 0]
    revisit = _revisits(pos, prefix, queries, params.revisit_m)
    mdist = np.sqrt(((pos[queries] - pos[match]) ** 2).sum(1))

    thresholds = np.unique(ddist)
    order = np.argsort(ddist, kind="stable")
    sorted_d = ddist[order]
    # Number of queries predicted positive at each threshold (distance <= threshold).
    n_pos = np.searchsorted(sorted_d, thresholds, side="right")
    good = np.concatenate([[0], np.cumsum(mdist[order] <= params.revisit_m)])
    bad = np.concatenate([[0], np.cumsum(mdist[order] > params.not_revisit_m)])
    rev = np.concatenate([[0], np.cumsum(revisit[order])])
    tp = good[n_pos]
    fp = bad[n_pos]
    fn = rev[-1] - rev[n_pos]
    tn = (len(queries) - n_pos) - fn
    has = tp > 0
    precision = np.where(has, tp / np.maximum(tp + fp, 1), 0.0)
    recall = np.where(has, tp / np.maximum(tp + fn, 1), 0.0)
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(denom), where=denom > 0)
    k = int(np.argmax(f1))
    perfect = has & (fp == 0)
    return LoopClosureResult(
        params,
        n,
        queries,
        match,
        ddist,
        mdist,
        revisit,
        thresholds,
        tp,
        fp,
        fn,
        tn,
        precision,
        recall,
        float(f1[k]),
        float(thresholds[k]) if has[k] else None,
        float(precision[k]),
        float(recall[k]),
        float(recall[perfect].max()) if perfect.any() else 0.0,
    )


def evaluate_loop_closure(
    checkpoint,
    sequence: str | os.PathLike,
    params: LoopClosureParams | None = None,
    *,
    batch_size: int = 16,
    device: str = "cpu",
    progress: bool = False,
) -> LoopClosureResult:
    """Loop closure of a checkpoint (path or :class:`Checkpoint`) on a sequence prepared by
    `prepare-sequence` (its run folder, or a dataset folder with one run)."""
    from transloc3d.data.lidar.sequence_file import load_prepared_sequence
    from transloc3d.eval.descriptors import embed_files
    from transloc3d.models.checkpoint import Checkpoint, read_checkpoint

    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else read_checkpoint(checkpoint)
    seq = load_prepared_sequence(sequence)
    params = params or LoopClosureParams()
    times = seq.timestamps_us / 1e6
    if times[-1] - times[0] < params.time_window_s:  # before any scan is embedded
        raise InputError(
            f"{seq.path}: no scan has a scan at least {params.time_window_s:g} s older "
            f"({len(times)} scans over {times[-1] - times[0]:.1f} s): nothing to query"
        )
    model = ckpt.build_model(device)
    desc = embed_files(model, seq.root, seq.files, batch_size, progress, desc="loop closure")
    try:
        result = loop_closure(desc, seq.timestamps_us / 1e6, seq.positions, params)
    except ValueError as exc:
        raise InputError(f"{seq.path}: {exc}") from None
    result.sequence = str(seq.path)
    result.checkpoint = "" if ckpt.path is None else str(Path(ckpt.path))
    result.checkpoint_hash = ckpt.hash
    result.frame = "" if seq.preprocess is None else seq.preprocess.frame
    return result
