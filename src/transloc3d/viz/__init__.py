"""Pictures of what a model does: Recall@N and precision-recall curves, retrievals, the ARF
branch weights, training curves (matplotlib, to PNG files). The names below load lazily, so
that importing the package does not import matplotlib or torch."""

from __future__ import annotations

from transloc3d.utils.lazy import lazy_exports

_EXPORTS = {
    "f1_max_point": "transloc3d.viz.curves",
    "plot_precision_recall": "transloc3d.viz.curves",
    "plot_recall_curves": "transloc3d.viz.curves",
    "find_retrievals": "transloc3d.viz.retrievals",
    "draw_retrievals": "transloc3d.viz.retrievals",
    "show_retrievals": "transloc3d.viz.retrievals",
    "arf_maps": "transloc3d.viz.arf",
    "draw_arf": "transloc3d.viz.arf",
    "show_arf": "transloc3d.viz.arf",
    "plot_training_curves": "transloc3d.viz.training",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
