"""Seeded mutations of a valid place index, each written with a valid checksum and loaded:
run as a script by test_index_fuzz.py (in a process of its own, so that a crash inside faiss
shows as a failed exit instead of taking pytest down). Prints one JSON line of counts."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from transloc3d.retrieval.index import IndexSpec, PlaceIndex
from transloc3d.retrieval.index_file import IndexHeader, PlaceIndexError, payload_sha256

FIELDS = [f for f in IndexHeader.__dataclass_fields__ if f not in ("schema", "version")]
VALUES = [-1, 0, 1, 3, 10**12, 2.5, "x", "", None, [], {}, [1, 2], {"a": 1}, True, "nan"]


def write(path: Path, header: dict, blob: np.ndarray, pos: np.ndarray, meta: bytes) -> None:
    header = {**header, "payload_sha256": payload_sha256(blob, pos, meta)}
    np.savez(
        path,
        header=np.frombuffer(json.dumps(header).encode(), np.uint8),
        index=blob,
        positions=pos,
        metadata=np.frombuffer(meta, np.uint8),
    )


def mutate(rng, header: dict, blob: np.ndarray, pos: np.ndarray, meta: bytes):
    header, blob, pos = dict(header), blob.copy(), pos.copy()
    what = rng.integers(8)
    if what == 0:  # a header field of another type or value
        header[FIELDS[rng.integers(len(FIELDS))]] = VALUES[rng.integers(len(VALUES))]
    elif what == 1:  # the faiss bytes: flipped
        for i in rng.integers(0, len(blob), rng.integers(1, 8)):
            blob[i] ^= np.uint8(1 << rng.integers(8))
    elif what == 2:  # the faiss bytes: cut or extended
        blob = (
            blob[: rng.integers(len(blob))]
            if rng.random() < 0.5
            else np.concatenate([blob, rng.integers(0, 256, rng.integers(1, 64)).astype(np.uint8)])
        )
    elif what == 3:  # positions: another shape
        pos = (
            pos.reshape(-1)[: rng.integers(pos.size)].reshape(-1, 1)
            if rng.random() < 0.5
            else (np.concatenate([pos, pos[:1]]))
        )
    elif what == 4:  # positions: not finite
        pos[rng.integers(len(pos)), 0] = np.nan
    elif what == 5:  # metadata: cut
        meta = meta[: rng.integers(len(meta))]
    elif what == 6:  # metadata: an entry of other types
        entries = json.loads(meta)
        entries[rng.integers(len(entries))] = VALUES[rng.integers(len(VALUES))]
        meta = json.dumps(entries).encode()
    else:  # metadata: a field of another type
        entries = json.loads(meta)
        key = ["run", "timestamp", "file", "extra"][rng.integers(4)]
        entries[rng.integers(len(entries))][key] = VALUES[rng.integers(len(VALUES))]
        meta = json.dumps(entries).encode()
    return header, blob, pos, meta


def main(folder: str, tries: int) -> int:
    folder = Path(folder)
    rng = np.random.default_rng(0)
    counts = {"tries": 0, "refused": 0, "loaded": 0}
    for kind in ("flat", "ivf", "hnsw"):
        x = rng.normal(size=(200, 16)).astype(np.float32)
        spec = IndexSpec(kind, nlist=4) if kind == "ivf" else IndexSpec(kind)
        index = PlaceIndex.build(
            x, rng.normal(size=(200, 2)), [{"run": "a", "timestamp": i} for i in range(200)],
            model_hash="m", checkpoint_hash="c", spec=spec,
        )  # fmt: skip
        good = index.save(folder / f"{kind}.npz")
        with np.load(good) as z:
            header = json.loads(z["header"].tobytes())
            parts = z["index"], z["positions"], z["metadata"].tobytes()
        for t in range(tries):
            path = folder / f"{kind}_{t}.npz"
            write(path, *mutate(rng, header, *parts))
            counts["tries"] += 1
            try:
                loaded = PlaceIndex.load(path)
            except PlaceIndexError as exc:
                if str(path) not in str(exc):
                    print(f"{path}: refused without its name: {exc}", file=sys.stderr)
                    return 1
                counts["refused"] += 1
                continue
            loaded.search(x[:3], 5)  # what loads, searches
            counts["loaded"] += 1
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2])))
