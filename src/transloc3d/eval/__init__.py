"""Evaluation under the PointNetVLAD protocol: recall metrics, descriptors, loop closure.

``evaluate_checkpoint(s)`` (``eval.evaluate``), ``loop_closure`` / ``evaluate_loop_closure``
(``eval.loop_closure``) and the metrics (``eval.metrics``) are importable from here; they load
lazily so that `transloc3d --help` stays fast.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "evaluate_checkpoint": "transloc3d.eval.evaluate",
    "evaluate_checkpoints": "transloc3d.eval.evaluate",
    "Evaluation": "transloc3d.eval.evaluate",
    "CheckpointEvaluation": "transloc3d.eval.evaluate",
    "DatasetEvaluation": "transloc3d.eval.evaluate",
    "LoopClosureParams": "transloc3d.eval.loop_closure",
    "LoopClosureResult": "transloc3d.eval.loop_closure",
    "loop_closure": "transloc3d.eval.loop_closure",
    "evaluate_loop_closure": "transloc3d.eval.loop_closure",
    "evaluate_sets": "transloc3d.eval.metrics",
    "RecallResult": "transloc3d.eval.metrics",
    "PairRecall": "transloc3d.eval.metrics",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
