"""The match threshold of a place index: the descriptor distance up to which a query's nearest
place counts as a known place, calibrated by loop closure on a sequence (its F1-max threshold).
"""

from __future__ import annotations

import os

from transloc3d.data.lidar.sequence_file import load_prepared_sequence
from transloc3d.errors import InputError
from transloc3d.eval.loops import LoopClosureResult
from transloc3d.retrieval.index import PlaceIndex
from transloc3d.retrieval.index_file import PlaceIndexError


def save_loop_closure_threshold(result: LoopClosureResult, index_path: str | os.PathLike) -> float:
    """Store ``result``'s F1-max descriptor distance as the match threshold of the place index
    at ``index_path`` (atomically) and return it. The index must hold descriptors of the same
    checkpoint and prepare raw scans as the sequence's submaps were (frame included); else, or
    when the result has no F1-max threshold, it is refused naming what differs."""
    index = PlaceIndex.load(index_path)
    if result.f1_threshold is None:
        why = "no true revisit" if not result.measurable else "no true positive at any threshold"
        raise InputError(f"{result.sequence}: no F1-max threshold to save ({why})")
    if index.checkpoint_hash != result.checkpoint_hash:
        raise PlaceIndexError(
            f"{index_path}: holds descriptors of checkpoint {index.checkpoint_hash[:12]}, the "
            f"threshold was calibrated with {result.checkpoint_hash[:12]}: distances of "
            "different weights are not comparable"
        )
    pre = load_prepared_sequence(result.sequence).preprocess
    if pre is not None and index.preprocess is not None and index.preprocess != pre:
        raise PlaceIndexError(
            f"{index_path}: prepares raw scans with {index.preprocess}, the sequence's submaps "
            f"were prepared with {pre}"
        )
    source = (
        f"loop-closure F1-max on {result.sequence} (F1 {result.f1_max:.4f}, precision "
        f"{result.f1_precision:.4f}, recall {result.f1_recall:.4f})"
    )
    index.set_threshold(result.f1_threshold, source)
    index.save(index_path)
    return result.f1_threshold
