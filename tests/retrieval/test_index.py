"""PlaceIndex: exact search against brute force, approximate kinds, files and their errors."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from transloc3d.data.lidar.preprocess import SubmapPreprocess
from transloc3d.retrieval.index import EntryMeta, IndexSpec, PlaceIndex, default_nlist
from transloc3d.retrieval.index_file import PlaceIndexError

D = 32


def clustered(n: int, seed: int = 0, places: int = 50) -> np.ndarray:
    """Descriptors around ``places`` random centres, as a model's are around its places."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(places, D))
    return (centres[rng.integers(0, places, n)] + 0.3 * rng.normal(size=(n, D))).astype("f4")


def brute_force(db: np.ndarray, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    d = np.sqrt(((q[:, None, :].astype("f8") - db[None].astype("f8")) ** 2).sum(-1))
    ids = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, ids, 1), ids


def make(n=600, spec=None, **kw) -> tuple[PlaceIndex, np.ndarray]:
    x = clustered(n)
    pos = np.stack([np.arange(n, dtype=float), -np.arange(n, dtype=float)], 1)
    metas = [{"run": f"r{i % 3}", "timestamp": 1000 + i, "file": f"f{i}.bin"} for i in range(n)]
    index = PlaceIndex.build(
        x, pos, metas, model_hash="m" * 64, checkpoint_hash="c" * 64, spec=spec, **kw
    )
    return index, x


def test_exact_index_returns_the_brute_force_top_k():
    index, x = make()
    q = clustered(40, seed=1)
    dist, ids = index.search(q, k=10)
    want_d, want_ids = brute_force(x, q, 10)
    # Random float descriptors have no ties at this precision, so the order is unique.
    assert (ids == want_ids).all()
    np.testing.assert_allclose(dist, want_d, rtol=1e-4, atol=1e-4)
    # k beyond the database is capped; one query gives the typed matches.
    assert index.search(q[:1], k=10_000)[1].shape == (1, 600)
    matches = index.query(q[0], k=3)
    assert [m.entry for m in matches] == want_ids[0, :3].tolist()
    assert [m.rank for m in matches] == [0, 1, 2]
    m = matches[0]
    assert m.meta == EntryMeta(f"r{m.entry % 3}", 1000 + m.entry, f"f{m.entry}.bin", {})
    assert m.position.tolist() == [m.entry, -m.entry]


def test_ivf_searching_every_list_is_exact_and_hnsw_finds_the_nearest():
    x = clustered(600)
    q = clustered(40, seed=1)
    want = brute_force(x, q, 5)[1]
    ivf, _ = make(spec=IndexSpec("ivf", nlist=8, nprobe=8))
    assert ivf.spec.nlist == 8
    assert (ivf.search(q, 5)[1] == want).all()  # all lists probed: an exhaustive search
    ivf.set_search_params(nprobe=1)
    assert ivf.spec.nprobe == 1
    hnsw, _ = make(spec=IndexSpec("hnsw", m=16, ef_search=128))
    top1 = hnsw.search(q, 1)[1][:, 0]
    assert (top1 == want[:, 0]).mean() >= 0.95


def test_default_nlist():
    assert default_nlist(10**6) == 4000 and default_nlist(10**4) == 256 and default_nlist(12) == 1


def test_ivf_needs_enough_descriptors_to_train():
    index = PlaceIndex(D, model_hash="m", checkpoint_hash="c", spec=IndexSpec("ivf", nlist=64))
    with pytest.raises(PlaceIndexError, match="at least nlist = 64"):
        index.add(clustered(10), np.zeros((10, 2)))


@pytest.mark.parametrize("kind", ["flat", "ivf", "hnsw"])
def test_save_and_load_round_trip(tmp_path, kind):
    spec = IndexSpec(kind, nlist=8) if kind == "ivf" else IndexSpec(kind)
    pre = SubmapPreprocess(crop=30.0, ground=0.2)
    index, x = make(spec=spec, preprocess=pre, model_config={"name": "minkloc3d"})
    path = index.save(tmp_path / "places.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["places.npz"]  # no temporary left behind
    back = PlaceIndex.load(path)
    q = clustered(20, seed=2)
    for a, b in zip(index.search(q, 7), back.search(q, 7), strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(back) == 600 and back.path == path
    assert back.spec == index.spec and back.preprocess == pre
    assert back.metadata == index.metadata
    np.testing.assert_array_equal(back.positions, index.positions)
    with np.load(path, allow_pickle=False) as z:
        head = json.loads(z["header"].tobytes())
        assert index.nbytes() == back.nbytes() == z["index"].size  # the faiss part of the file
    assert head["schema"] == "transloc3d.place_index" and head["version"] == 2
    assert (head["model_hash"], head["checkpoint_hash"]) == ("m" * 64, "c" * 64)
    assert head["descriptor_size"] == D and head["kind"] == kind and head["count"] == 600
    assert head["preprocess"] == pre.to_dict() and len(head["payload_sha256"]) == 64
    np.testing.assert_allclose(back.descriptors(), x)


def test_an_empty_database_is_a_clear_error(tmp_path):
    index = PlaceIndex(D, model_hash="m", checkpoint_hash="c")
    path = index.save(tmp_path / "empty.npz")
    back = PlaceIndex.load(path)
    assert len(back) == 0
    with pytest.raises(PlaceIndexError, match=rf"{path}: the database is empty"):
        back.search(np.zeros(D), 1)


def test_another_model_and_another_descriptor_size_are_refused(tmp_path):
    index, _ = make()
    path = index.save(tmp_path / "i.npz")
    back = PlaceIndex.load(path)
    with pytest.raises(PlaceIndexError, match=rf"{path}: holds descriptors of size 32, .* 16"):
        back.check_model("m" * 64, "c" * 64, 16)
    with pytest.raises(PlaceIndexError, match=rf"{path}: was built by another model"):
        back.check_model("x" * 64, "c" * 64, D)
    with pytest.raises(PlaceIndexError, match=rf"{path}: was built with other weights"):
        back.check_model("m" * 64, "y" * 64, D)
    back.check_model("m" * 64, "c" * 64, D)  # the right one passes
    with pytest.raises(PlaceIndexError, match=rf"{path}: query descriptors of size 16"):
        back.search(np.zeros((1, 16)), 1)
    with pytest.raises(PlaceIndexError, match="descriptors of size 16"):
        back.add(np.zeros((1, 16)), np.zeros((1, 2)))
    with pytest.raises(PlaceIndexError, match="non-finite"):
        back.search(np.full(D, np.nan), 1)


def _rewrite(path, **replace) -> None:
    """Rewrite an index file with some members replaced (bytes or arrays)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(replace)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def test_corrupt_truncated_and_foreign_files_name_the_file(tmp_path):
    index, _ = make()
    good = index.save(tmp_path / "good.npz")
    data = good.read_bytes()

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(PlaceIndexError, match=rf"{truncated}: not a readable place index"):
        PlaceIndex.load(truncated)

    # One flipped byte inside the faiss payload: the zip CRC or the checksum catches it.
    flipped = tmp_path / "flipped.npz"
    raw = bytearray(data)
    raw[len(raw) // 2] ^= 0xFF
    flipped.write_bytes(bytes(raw))
    with pytest.raises(PlaceIndexError, match=rf"{flipped}: "):
        PlaceIndex.load(flipped)

    # A payload altered consistently for the zip format but not for the header's checksum.
    tampered = tmp_path / "tampered.npz"
    tampered.write_bytes(data)
    with np.load(tampered, allow_pickle=False) as z:
        blob = z["index"].copy()
    blob[-5] ^= 1
    _rewrite(tampered, index=blob)
    with pytest.raises(PlaceIndexError, match=rf"{tampered}: .*does not match its checksum"):
        PlaceIndex.load(tampered)

    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(PlaceIndexError, match=rf"{other}: not a transloc3d place index"):
        PlaceIndex.load(other)

    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(PlaceIndexError, match=rf"{text}: not a readable place index"):
        PlaceIndex.load(text)

    with pytest.raises(FileNotFoundError, match="missing.npz"):
        PlaceIndex.load(tmp_path / "missing.npz")


def test_loading_never_unpickles(tmp_path):
    # A member stored as a pickled object array would run code on load with allow_pickle=True.
    index, _ = make()
    path = index.save(tmp_path / "i.npz")
    _rewrite(path, metadata=np.array([{"run": "x"}], dtype=object))
    with pytest.raises(PlaceIndexError, match=rf"{path}: not a readable place index"):
        PlaceIndex.load(path)


def test_newer_schema_is_refused(tmp_path):
    index, _ = make(n=50)
    path = index.save(tmp_path / "i.npz")
    with np.load(path, allow_pickle=False) as z:
        head = json.loads(z["header"].tobytes())
    head["version"] = 99
    _rewrite(path, header=np.frombuffer(json.dumps(head).encode(), dtype=np.uint8))
    with pytest.raises(PlaceIndexError, match="schema version 99"):
        PlaceIndex.load(path)


def test_bad_specs_and_entries():
    with pytest.raises(ValueError, match="index kind 'lsh'"):
        IndexSpec("lsh")
    with pytest.raises(ValueError, match="nprobe"):
        IndexSpec("ivf", nprobe=0)
    index = PlaceIndex(D, model_hash="m", checkpoint_hash="c")
    with pytest.raises(PlaceIndexError, match="positions of 3 values"):
        index.add(clustered(2), np.zeros((2, 3)))
    with pytest.raises(PlaceIndexError, match="1 metadata for 2 entries"):
        index.add(clustered(2), np.zeros((2, 2)), [{}])
