"""The place database: descriptors in a faiss index, with positions and per-entry metadata.

Kinds: ``flat`` (exact, ``IndexFlatL2``, the default), ``ivf`` (``IndexIVFFlat``: k-means
lists, ``nprobe`` of them searched) and ``hnsw`` (``IndexHNSWFlat``: a proximity graph). Entry
ids are their insertion order. Distances are Euclidean (faiss returns squared L2; we report the
root). The file an index is saved to, and how it is checked when read:
:mod:`transloc3d.retrieval.index_file`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from transloc3d.data.lidar.preprocess import SubmapPreprocess
from transloc3d.errors import InputError
from transloc3d.retrieval.index_file import (
    KINDS,
    IndexHeader,
    PlaceIndexError,
    read_index_file,
    write_index_file,
)


def _faiss():
    import faiss

    return faiss


@dataclass(frozen=True)
class IndexSpec:
    """Which faiss index and its parameters.

    ``ivf``: ``nlist`` lists (default: about 4 sqrt(n) at the first add, at most n / 39),
    ``nprobe`` searched, trained on a sample of max(``train_size``, 39 nlist) entries.
    ``hnsw``: ``m`` links per node, ``ef_construction`` and ``ef_search`` candidate-list sizes.
    """

    kind: str = "flat"
    nlist: int | None = None
    nprobe: int = 16
    train_size: int = 100_000
    m: int = 16
    ef_construction: int = 40
    ef_search: int = 128
    seed: int = 1234

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"index kind {self.kind!r}: expected one of {', '.join(KINDS)}")
        for name in ("nprobe", "train_size", "m", "ef_construction", "ef_search"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"index parameter {name} = {v!r} must be a positive integer")
        if self.nlist is not None and (
            not isinstance(self.nlist, (int, np.integer)) or self.nlist < 1
        ):
            raise InputError(f"index parameter nlist = {self.nlist!r} must be a positive integer")

    def params(self) -> dict:
        """The parameters that matter for this kind (stored in the header)."""
        if self.kind == "ivf":
            return {
                "nlist": self.nlist,
                "nprobe": self.nprobe,
                "train_size": self.train_size,
                "seed": self.seed,
            }
        if self.kind == "hnsw":
            return {
                "m": self.m,
                "ef_construction": self.ef_construction,
                "ef_search": self.ef_search,
            }
        return {}

    @classmethod
    def from_header(cls, kind: str, params: dict) -> IndexSpec:
        return cls(kind=kind, **params)


def default_nlist(n: int) -> int:
    """IVF lists for n entries: about 4 sqrt(n), and at least 39 training points per list
    (faiss's k-means warns below that)."""
    return int(max(1, min(round(4 * np.sqrt(n)), n // 39)))


@dataclass
class EntryMeta:
    """What an index knows about an entry besides its descriptor and position."""

    run: str = ""
    timestamp: int | None = None
    file: str = ""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_value(cls, value) -> EntryMeta:
        """From an EntryMeta, None, or a dict (keys other than run/timestamp/file go to extra)."""
        if value is None:
            return cls()
        if isinstance(value, EntryMeta):
            return value
        if not isinstance(value, dict):
            raise InputError(
                f"entry metadata must be a dict or EntryMeta, got {type(value).__name__}"
            )
        d = dict(value)
        extra = dict(d.pop("extra", None) or {})
        run, ts, file = d.pop("run", ""), d.pop("timestamp", None), d.pop("file", "")
        extra.update(d)
        return cls(str(run), None if ts is None else int(ts), str(file), extra)


@dataclass
class PlaceMatch:
    """One retrieved database entry. ``known``: whether its descriptor distance is within the
    index's match threshold (a known place) or not; None when no threshold is set."""

    rank: int
    entry: int
    distance: float
    position: np.ndarray
    meta: EntryMeta
    known: bool | None = None

    def to_dict(self) -> dict:
        return {
            "rank": self.rank,
            "entry": self.entry,
            "distance": self.distance,
            "known": self.known,
            "position": self.position.tolist(),
            **self.meta.to_dict(),
        }


class PlaceIndex:
    """Descriptors of places in a faiss index, with their positions and metadata.

    The model's and checkpoint's hashes travel with the index, so that a query embedded by
    another network is refused (:meth:`check_model`) instead of silently returning nonsense.
    """

    def __init__(
        self,
        descriptor_size: int,
        *,
        model_hash: str,
        checkpoint_hash: str,
        spec: IndexSpec | None = None,
        preprocess: SubmapPreprocess | dict | None = None,
        position_dims: int = 2,
        model_config: dict | None = None,
    ):
        if int(descriptor_size) < 1:
            raise InputError(f"descriptor size {descriptor_size} must be positive")
        if int(position_dims) < 1:
            raise InputError(f"position_dims {position_dims} must be positive")
        self.spec = spec or IndexSpec()
        if isinstance(preprocess, dict):
            preprocess = SubmapPreprocess.from_dict(preprocess)
        self.descriptor_size = int(descriptor_size)
        self.model_hash = model_hash
        self.checkpoint_hash = checkpoint_hash
        self.preprocess: SubmapPreprocess | None = preprocess
        self.position_dims = int(position_dims)
        self.model_config = model_config
        #: Descriptor distance beyond which a query is "not a known place" (None: no verdict).
        self.threshold: float | None = None
        self.threshold_source = ""
        self.path: Path | None = None
        self.positions = np.zeros((0, self.position_dims))
        self.metadata: list[EntryMeta] = []
        self._index = None  # created at the first add (an IVF index is trained on it)

    # --- building ---------------------------------------------------------------------------

    def _where(self) -> str:
        return str(self.path) if self.path is not None else "place index"

    def _create(self, first: np.ndarray):
        faiss = _faiss()
        d, spec = self.descriptor_size, self.spec
        if spec.kind == "flat":
            return faiss.IndexFlatL2(d)
        if spec.kind == "hnsw":
            index = faiss.IndexHNSWFlat(d, spec.m)
            index.hnsw.efConstruction = spec.ef_construction
            index.hnsw.efSearch = spec.ef_search
            return index
        nlist = spec.nlist or default_nlist(len(first))
        if len(first) < nlist:
            raise PlaceIndexError(
                f"{self._where()}: an IVF index is trained on its first add, which needs at "
                f"least nlist = {nlist} descriptors (got {len(first)}); add more at once or "
                "use kind 'flat' or 'hnsw'"
            )
        quantizer = faiss.IndexFlatL2(d)
        index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_L2)
        rng = np.random.default_rng(spec.seed)
        # faiss's k-means wants at least 39 points per list; fewer leave lists poorly placed.
        size = max(spec.train_size, 39 * nlist)
        sample = first
        if len(first) > size:
            sample = first[np.sort(rng.choice(len(first), size, replace=False))]
        index.cp.seed = spec.seed
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
        index.nprobe = spec.nprobe
        self.spec = IndexSpec(**{**asdict(spec), "nlist": nlist})
        return index

    def add(self, descriptors, positions, metadata=None) -> np.ndarray:
        """Append entries; returns their ids. ``metadata``: one dict / EntryMeta per entry."""
        x = np.ascontiguousarray(np.asarray(descriptors, dtype=np.float32))
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.descriptor_size:
            raise PlaceIndexError(
                f"{self._where()}: descriptors of size {x.shape[-1] if x.ndim else '?'} "
                f"(shape {x.shape}), this index holds size {self.descriptor_size}"
            )
        pos = np.asarray(positions, dtype=np.float64).reshape(len(x), -1)
        if pos.shape[1] != self.position_dims:
            raise PlaceIndexError(
                f"{self._where()}: positions of {pos.shape[1]} values, this index holds "
                f"{self.position_dims}"
            )
        if not np.isfinite(x).all():
            raise PlaceIndexError(f"{self._where()}: descriptors to add contain non-finite values")
        if not np.isfinite(pos).all():
            raise PlaceIndexError(f"{self._where()}: positions to add contain non-finite values")
        metas = [None] * len(x) if metadata is None else list(metadata)
        if len(metas) != len(x):
            raise PlaceIndexError(f"{self._where()}: {len(metas)} metadata for {len(x)} entries")
        metas = [EntryMeta.from_value(m) for m in metas]
        if len(x) == 0:
            return np.zeros(0, dtype=np.int64)
        if self._index is None:
            self._index = self._create(x)
        start = len(self)
        self._index.add(x)
        self.positions = np.concatenate([self.positions, pos])
        self.metadata += metas
        return np.arange(start, start + len(x))

    @classmethod
    def build(
        cls,
        descriptors,
        positions,
        metadata=None,
        *,
        model_hash: str,
        checkpoint_hash: str,
        spec: IndexSpec | None = None,
        preprocess: SubmapPreprocess | dict | None = None,
        model_config: dict | None = None,
    ) -> PlaceIndex:
        """An index holding ``descriptors`` (n, D) at ``positions`` (n, d)."""
        x = np.asarray(descriptors)
        pos = np.asarray(positions, dtype=np.float64).reshape(len(x), -1)
        index = cls(
            x.shape[1],
            model_hash=model_hash,
            checkpoint_hash=checkpoint_hash,
            spec=spec,
            preprocess=preprocess,
            position_dims=pos.shape[1],
            model_config=model_config,
        )
        index.add(x, pos, metadata)
        return index

    def __len__(self) -> int:
        return 0 if self._index is None else int(self._index.ntotal)

    # --- searching --------------------------------------------------------------------------

    def set_search_params(self, nprobe: int | None = None, ef_search: int | None = None) -> None:
        """Change the search effort of an approximate index (kept in the header on save)."""
        changes = {}
        if nprobe is not None:
            changes["nprobe"] = nprobe
        if ef_search is not None:
            changes["ef_search"] = ef_search
        self.spec = IndexSpec(**{**asdict(self.spec), **changes})
        self._apply_search_params()

    def _apply_search_params(self) -> None:
        if self._index is None:
            return
        faiss = _faiss()
        if self.spec.kind == "ivf":
            faiss.extract_index_ivf(self._index).nprobe = self.spec.nprobe
        elif self.spec.kind == "hnsw":
            self._index.hnsw.efSearch = self.spec.ef_search

    def search(self, queries, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
        """(distances, ids), each (q, min(k, n)): Euclidean distances, ascending."""
        if len(self) == 0:
            raise PlaceIndexError(f"{self._where()}: the database is empty (0 entries)")
        q = np.ascontiguousarray(np.asarray(queries, dtype=np.float32))
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.descriptor_size:
            raise PlaceIndexError(
                f"{self._where()}: query descriptors of size {q.shape[-1]}, the index holds "
                f"size {self.descriptor_size} (another model?)"
            )
        if not np.isfinite(q).all():
            raise PlaceIndexError(f"{self._where()}: query descriptors contain non-finite values")
        if not isinstance(k, (int, np.integer)) or k < 1:
            raise InputError(f"k = {k!r} must be a positive integer")
        k = min(int(k), len(self))
        d2, ids = self._index.search(q, k)
        return np.sqrt(np.maximum(d2, 0.0)), ids.astype(np.int64)

    def query(self, descriptor, k: int = 5, threshold: float | None = None) -> list[PlaceMatch]:
        """The top-k entries of one descriptor, with their positions and metadata, each marked
        known or not by ``threshold`` (default: the index's own, see :meth:`set_threshold`)."""
        d, ids = self.search(np.asarray(descriptor).reshape(1, -1), k)
        limit = self.threshold if threshold is None else _check_threshold(threshold)
        # An approximate index may return fewer than k entries (id -1).
        return [
            PlaceMatch(
                r,
                int(i),
                float(dist),
                self.positions[i].copy(),
                self.metadata[i],
                None if limit is None else bool(dist <= limit),
            )
            for r, (dist, i) in enumerate(zip(d[0], ids[0], strict=True))
            if i >= 0
        ]

    def set_threshold(self, threshold: float | None, source: str = "") -> None:
        """The descriptor distance up to which a match is a known place (saved with the index);
        ``source`` says where it came from (set by hand, a loop-closure calibration). None
        removes it."""
        self.threshold = None if threshold is None else _check_threshold(threshold)
        self.threshold_source = "" if threshold is None else str(source)

    def nbytes(self) -> int:
        """Bytes of the faiss index as it is written to a file (0 while empty)."""
        return 0 if self._index is None else int(_faiss().serialize_index(self._index).size)

    def descriptors(self) -> np.ndarray:
        """(n, D) float32 descriptors of every entry, reconstructed from the index."""
        if len(self) == 0:
            return np.zeros((0, self.descriptor_size), dtype=np.float32)
        faiss = _faiss()
        if self.spec.kind == "ivf":
            faiss.extract_index_ivf(self._index).make_direct_map()
        return self._index.reconstruct_n(0, len(self))

    # --- model checks -------------------------------------------------------------------------

    def check_model(
        self, model_hash: str, checkpoint_hash: str, descriptor_size: int, what: str = "the model"
    ) -> None:
        """Refuse a network other than the one the index was built with (naming both)."""
        if descriptor_size != self.descriptor_size:
            raise PlaceIndexError(
                f"{self._where()}: holds descriptors of size {self.descriptor_size}, "
                f"{what} makes size {descriptor_size}"
            )
        if model_hash != self.model_hash:
            raise PlaceIndexError(
                f"{self._where()}: was built by another model (model hash "
                f"{self.model_hash[:12]}, {what}: {model_hash[:12]})"
            )
        if checkpoint_hash != self.checkpoint_hash:
            raise PlaceIndexError(
                f"{self._where()}: was built with other weights of this model (checkpoint hash "
                f"{self.checkpoint_hash[:12]}, {what}: {checkpoint_hash[:12]}); descriptors of "
                "different weights are not comparable"
            )

    # --- files --------------------------------------------------------------------------------

    def header(self) -> IndexHeader:
        return IndexHeader(
            self.model_hash,
            self.checkpoint_hash,
            self.descriptor_size,
            self.spec.kind,
            self.spec.params(),
            None if self.preprocess is None else self.preprocess.to_dict(),
            self.position_dims,
            len(self),
            self.model_config,
            self.threshold,
            self.threshold_source,
        )

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write the index to ``path`` (default: where it was loaded from) atomically
        (:func:`~transloc3d.retrieval.index_file.write_index_file`)."""
        path = Path(path) if path is not None else self.path
        if path is None:
            raise InputError("save: no path given and the index was not loaded from a file")
        faiss = _faiss()
        index = self._index
        if index is not None and hasattr(faiss, "index_gpu_to_cpu") and _on_gpu(index):
            index = faiss.index_gpu_to_cpu(index)
        blob = (
            np.asarray(faiss.serialize_index(index), dtype=np.uint8)
            if index is not None
            else np.zeros(0, dtype=np.uint8)
        )
        metadata = [m.to_dict() for m in self.metadata]
        self.path = write_index_file(path, self.header(), blob, self.positions, metadata)
        return self.path

    @classmethod
    def load(cls, path: str | os.PathLike) -> PlaceIndex:
        """Read an index file (validated by
        :func:`~transloc3d.retrieval.index_file.read_index_file`); a missing, truncated,
        corrupt or foreign file raises naming it."""
        path = Path(path)
        f = read_index_file(path)
        header = f.header
        try:
            out = cls(
                header.descriptor_size,
                model_hash=header.model_hash,
                checkpoint_hash=header.checkpoint_hash,
                spec=IndexSpec.from_header(header.kind, header.params),
                preprocess=header.preprocess,
                position_dims=header.position_dims,
                model_config=header.model_config,
            )
            if header.match_threshold is not None:
                out.set_threshold(header.match_threshold, header.match_threshold_source)
        except (TypeError, ValueError) as exc:
            raise PlaceIndexError(f"{path}: malformed index header ({exc})") from None
        out.path = path
        out.positions = f.positions
        out.metadata = [EntryMeta.from_value(m) for m in f.metadata]
        if header.count:
            try:
                out._index = _faiss().deserialize_index(f.blob)
            except RuntimeError as exc:  # faiss's own checks of what it reads
                text = str(exc).strip()
                first = text.splitlines()[0] if text else type(exc).__name__
                raise PlaceIndexError(f"{path}: faiss cannot read the index ({first})") from None
            out._apply_search_params()
        return out

    # --- devices ------------------------------------------------------------------------------

    def to_gpu(self, device: int = 0) -> PlaceIndex:
        """Search on a GPU (needs faiss-gpu; flat and IVF only: faiss has no GPU HNSW).

        Saving copies the index back to the CPU first, so files are the same either way.
        """
        faiss = _faiss()
        if not hasattr(faiss, "StandardGpuResources") or faiss.get_num_gpus() < 1:
            raise PlaceIndexError(f"{self._where()}: this faiss has no GPU support (faiss-cpu)")
        if self.spec.kind == "hnsw":
            raise PlaceIndexError(f"{self._where()}: faiss has no GPU HNSW; use flat or ivf")
        if self._index is not None:
            self._gpu_res = faiss.StandardGpuResources()
            self._index = faiss.index_cpu_to_gpu(self._gpu_res, device, self._index)
        return self


def _check_threshold(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InputError(f"match threshold {value!r} is not a number")
    if not (np.isfinite(value) and value >= 0):
        raise InputError(f"match threshold {value!r} must be a finite distance >= 0")
    return float(value)


def _on_gpu(index) -> bool:
    return "Gpu" in type(index).__name__
