"""The place database: descriptors and positions in a faiss index, and the recogniser.

``PlaceIndex`` (``retrieval.index``) and ``PlaceRecognizer`` (``retrieval.recognizer``) are
importable from here; they load lazily so that `transloc3d --help` does not import faiss or torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "EntryMeta": "transloc3d.retrieval.index",
    "IndexSpec": "transloc3d.retrieval.index",
    "PlaceIndex": "transloc3d.retrieval.index",
    "PlaceIndexError": "transloc3d.retrieval.index",
    "PlaceMatch": "transloc3d.retrieval.index",
    "CloudError": "transloc3d.retrieval.recognizer",
    "PlaceRecognizer": "transloc3d.retrieval.recognizer",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
