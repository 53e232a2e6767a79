"""Evaluation under the PointNetVLAD protocol: recall metrics, descriptors, loop closure.

``evaluate_checkpoint(s)`` (``eval.evaluate``), ``loop_closure`` / ``evaluate_loop_closure``
(``eval.loops``) and the metrics (``eval.metrics``) are importable from here; they load
lazily so that `transloc3d --help` stays fast.
"""

from __future__ import annotations

from transloc3d.utils.lazy import lazy_exports

_EXPORTS = {
    "evaluate_checkpoint": "transloc3d.eval.evaluate",
    "evaluate_checkpoints": "transloc3d.eval.evaluate",
    "Evaluation": "transloc3d.eval.evaluate",
    "CheckpointEvaluation": "transloc3d.eval.evaluate",
    "DatasetEvaluation": "transloc3d.eval.evaluate",
    "LoopClosureParams": "transloc3d.eval.loops",
    "LoopClosureResult": "transloc3d.eval.loops",
    "loop_closure": "transloc3d.eval.loops",
    "evaluate_loop_closure": "transloc3d.eval.loops",
    "evaluate_sets": "transloc3d.eval.metrics",
    "RecallResult": "transloc3d.eval.metrics",
    "PairRecall": "transloc3d.eval.metrics",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
