"""The place index's file: one ``.npz`` (``np.savez``, loaded with ``allow_pickle=False``, so
loading never runs code from the file) holding

- ``header``: UTF-8 JSON bytes: schema and version, the model's hash (its config) and the
  checkpoint's hash (config and weights), the descriptor size, the kind and its parameters, the
  preprocessing of raw scans (or null; its ``frame`` is the frame convention of the entries),
  the match threshold (or null) and where it came from, the entry count and a SHA-256 of the
  payload;
- ``index``: the bytes of ``faiss.serialize_index``; ``positions``: (n, d) float64;
  ``metadata``: UTF-8 JSON bytes, one object per entry (run, timestamp, file, extra).

:func:`read_index_file` verifies the checksum and validates every part (the header's field
types, the positions' shape, the metadata, the faiss part's kind, size and count) before faiss
reads a byte, so a truncated, corrupt or crafted file is a clear error naming it, never a
crash inside faiss. :func:`write_index_file` writes atomically (temporary file + rename).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from transloc3d.errors import InputError, MissingFileError
from transloc3d.utils.io import atomic_path

SCHEMA = "transloc3d.place_index"
#: 2 added the match threshold; version 1 files are read as having none.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
KINDS = ("flat", "ivf", "hnsw")
MEMBERS = ("header", "index", "positions", "metadata")


class PlaceIndexError(InputError):
    """An index file or an operation on an index that cannot be used; the message names it."""


@dataclass
class IndexHeader:
    """The schema header of an index file."""

    model_hash: str
    checkpoint_hash: str
    descriptor_size: int
    kind: str
    params: dict
    preprocess: dict | None
    position_dims: int
    count: int = 0
    model_config: dict | None = None
    match_threshold: float | None = None
    match_threshold_source: str = ""
    payload_sha256: str = ""
    schema: str = SCHEMA
    version: int = SCHEMA_VERSION

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), sort_keys=True).encode()


def payload_sha256(index_bytes: np.ndarray, positions: np.ndarray, metadata: bytes) -> str:
    """The checksum of an index file's payload (its faiss bytes, positions and metadata)."""
    h = hashlib.sha256()
    for part in (index_bytes.tobytes(), np.ascontiguousarray(positions, "<f8").tobytes(), metadata):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


@dataclass
class IndexFile:
    """The validated parts of an index file: its header, the faiss bytes, the (count, dims)
    positions and one metadata dict per entry."""

    header: IndexHeader
    blob: np.ndarray
    positions: np.ndarray
    metadata: list[dict]


def write_index_file(
    path: str | os.PathLike, header: IndexHeader, blob: np.ndarray, positions, metadata
) -> Path:
    """Write the parts to ``path`` atomically, the header's checksum set from the payload."""
    meta = json.dumps(metadata).encode()
    header.payload_sha256 = payload_sha256(blob, positions, meta)
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            header=np.frombuffer(header.to_json(), dtype=np.uint8),
            index=blob,
            positions=np.ascontiguousarray(positions, "<f8"),
            metadata=np.frombuffer(meta, dtype=np.uint8),
        )
    return path


def read_index_file(path: str | os.PathLike) -> IndexFile:
    """The parts of the index file at ``path``, every one validated (module docstring); a
    missing, truncated, corrupt, crafted or foreign file raises naming it."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: index file not found")
    size = path.stat().st_size
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = set(MEMBERS) - set(z.files)
            if missing:
                raise PlaceIndexError(
                    f"{path}: not a transloc3d place index (lacks {', '.join(sorted(missing))})"
                )
            arrays = {k: z[k] for k in MEMBERS}
    except PlaceIndexError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise PlaceIndexError(
            f"{path}: not a readable place index ({size} bytes; truncated or corrupt?): "
            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    try:
        head = json.loads(arrays["header"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlaceIndexError(f"{path}: unreadable index header ({exc})") from None
    if not isinstance(head, dict) or head.get("schema") != SCHEMA:
        raise PlaceIndexError(f"{path}: not a transloc3d place index (schema {SCHEMA})")
    if head.get("version") not in READABLE_VERSIONS:
        raise PlaceIndexError(
            f"{path}: index schema version {head.get('version')!r}, this transloc3d reads "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    try:
        header = IndexHeader(**head)
    except TypeError as exc:
        raise PlaceIndexError(f"{path}: malformed index header ({exc})") from None
    _check_header_types(header, path)
    blob, pos, meta = arrays["index"], arrays["positions"], arrays["metadata"]
    if blob.dtype != np.uint8 or meta.dtype != np.uint8 or pos.dtype != np.float64:
        raise PlaceIndexError(f"{path}: index arrays have unexpected types (corrupt?)")
    if payload_sha256(blob, pos, meta.tobytes()) != header.payload_sha256:
        raise PlaceIndexError(
            f"{path}: the index payload does not match its checksum (corrupt or truncated)"
        )
    count = header.count
    if pos.ndim != 2 or pos.shape != (count, header.position_dims):
        raise PlaceIndexError(
            f"{path}: positions of shape {pos.shape}, the header says "
            f"({count}, {header.position_dims})"
        )
    if not np.isfinite(pos).all():
        raise PlaceIndexError(f"{path}: non-finite positions")
    metadata = _read_metadata(meta, count, path)
    if count == 0 and len(blob):
        raise PlaceIndexError(f"{path}: an index of 0 entries with {len(blob)} bytes of data")
    if count:
        _check_faiss_blob(blob, header, path)
    return IndexFile(header, blob, pos, metadata)


#: The types of the header's fields (a crafted file must not reach faiss or numpy with others).
_HEADER_TYPES = {
    "model_hash": str,
    "checkpoint_hash": str,
    "descriptor_size": int,
    "kind": str,
    "params": dict,
    "preprocess": (dict, type(None)),
    "position_dims": int,
    "count": int,
    "model_config": (dict, type(None)),
    "match_threshold": (int, float, type(None)),
    "match_threshold_source": str,
    "payload_sha256": str,
}
#: faiss's four-character code of each kind's serialised index.
_FOURCC = {"flat": b"IxF2", "ivf": b"IwFl", "hnsw": b"IHNf"}
#: faiss's index header: fourcc, d (int32), ntotal (int64), two int64, is_trained, metric.
_FAISS_HEADER = 4 + 4 + 8 + 8 + 8 + 1 + 4


def _check_header_types(header: IndexHeader, path: Path) -> None:
    for name, types in _HEADER_TYPES.items():
        value = getattr(header, name)
        if not isinstance(value, types) or isinstance(value, bool):
            raise PlaceIndexError(
                f"{path}: malformed index header: {name} = {value!r} ({type(value).__name__})"
            )
    for name in ("descriptor_size", "position_dims"):
        if getattr(header, name) < 1:
            raise PlaceIndexError(f"{path}: malformed index header: {name} must be positive")
    if header.count < 0 or header.kind not in KINDS:
        raise PlaceIndexError(
            f"{path}: malformed index header: count {header.count}, kind {header.kind!r}"
        )


def _read_metadata(meta: np.ndarray, count: int, path: Path) -> list[dict]:
    """The per-entry metadata: a JSON list of ``count`` objects, each refused naming it."""
    try:
        metas = json.loads(meta.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlaceIndexError(f"{path}: unreadable metadata ({exc})") from None
    if not isinstance(metas, list) or len(metas) != count:
        n = len(metas) if isinstance(metas, list) else type(metas).__name__
        raise PlaceIndexError(f"{path}: metadata of {n} entries, the header says {count}")
    out = []
    for i, m in enumerate(metas):
        bad = not isinstance(m, dict) or not isinstance(m.get("extra", {}), dict)
        bad = bad or not isinstance(m.get("run", ""), str) or not isinstance(m.get("file", ""), str)
        ts = m.get("timestamp") if isinstance(m, dict) else None
        if bad or not (ts is None or (isinstance(ts, int) and not isinstance(ts, bool))):
            raise PlaceIndexError(f"{path}: metadata of entry {i} is malformed: {str(m)[:80]}")
        out.append(m)
    return out


def _check_faiss_blob(blob: np.ndarray, header: IndexHeader, path: Path) -> None:
    """The faiss bytes must be an index of the header's kind, size and count before faiss
    reads them (for ``flat``, whose layout is fixed, their exact length too)."""
    raw = blob.tobytes()
    if blob.ndim != 1 or len(raw) < _FAISS_HEADER:
        raise PlaceIndexError(f"{path}: the faiss part has {len(raw)} bytes: not an index")
    if raw[:4] != _FOURCC[header.kind]:
        raise PlaceIndexError(
            f"{path}: the faiss part is a {raw[:4]!r} index, the header says {header.kind}"
        )
    d = int(np.frombuffer(raw[4:8], "<i4")[0])
    ntotal = int(np.frombuffer(raw[8:16], "<i8")[0])
    if (d, ntotal) != (header.descriptor_size, header.count):
        raise PlaceIndexError(
            f"{path}: faiss index of {ntotal} x {d} but the header says {header.count} x "
            f"{header.descriptor_size}"
        )
    expected = _FAISS_HEADER + 8 + 4 * d * ntotal
    if header.kind == "flat" and len(raw) != expected:
        raise PlaceIndexError(
            f"{path}: a flat index of {ntotal} x {d} is {expected} bytes, not {len(raw)}"
        )
