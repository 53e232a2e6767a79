"""PlaceRecognizer: raw scans prepared as prepare-sequence prepares them, files, bad clouds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.eval.helpers import make_checkpoint, place_cloud, street_scan, street_world
from transloc3d.data.lidar.preprocess import SubmapPreprocess, preprocess_points
from transloc3d.models.checkpoint import read_checkpoint
from transloc3d.retrieval.index import PlaceIndex
from transloc3d.retrieval.index_file import PlaceIndexError
from transloc3d.retrieval.recognizer import CloudError, PlaceRecognizer

WORLD = street_world(np.random.default_rng(0))
PLACES = (0.0, 40.0, 80.0)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "m.pt", 0)


@pytest.fixture(scope="module")
def rec(ckpt):
    """Three places of the street; the tests only query and save it."""
    r = PlaceRecognizer.from_checkpoint(ckpt)
    for x in PLACES:
        r.add(street_scan(WORLD, x), (x, 0.0), {"run": "drive", "timestamp": int(x), "file": ""})
    return r


def test_a_raw_scan_is_prepared_and_embedded_as_prepare_sequence_does(rec, ckpt):
    scan = street_scan(WORLD, 40.0)
    # Independently: the shared preprocessing with default parameters, then the network.
    model = read_checkpoint(ckpt).build_model()
    want = model.embed([torch.from_numpy(preprocess_points(scan, SubmapPreprocess())).float()])
    np.testing.assert_allclose(rec.describe([scan])[0], want[0].numpy(), rtol=1e-5, atol=1e-6)
    matches = rec.query(scan, k=3)
    assert [m.entry for m in matches][0] == 1 and matches[0].distance == pytest.approx(0, abs=1e-5)
    assert matches[0].meta.timestamp == 40 and matches[0].position.tolist() == [40.0, 0.0]
    assert sorted(m.entry for m in matches) == [0, 1, 2] and len(rec) == 3


def test_non_finite_points_of_a_raw_scan_are_dropped_as_prepare_sequence_drops_them(rec):
    scan = street_scan(WORLD, 80.0)
    holes = np.insert(scan, [5, 500, 9000], np.nan, axis=0)
    np.testing.assert_allclose(rec.describe([holes]), rec.describe([scan]), atol=1e-6)


def test_prepared_submaps_and_add_many(ckpt):
    r = PlaceRecognizer.from_checkpoint(ckpt)
    clouds = [place_cloud(p, "a") for p in range(4)]
    ids = r.add_many(clouds, [(p, 0.0) for p in range(4)], prepared=True)
    assert ids.tolist() == [0, 1, 2, 3]
    assert r.query(clouds[2], k=1, prepared=True)[0].entry == 2


def test_save_and_load_keep_the_preprocessing_and_the_results(rec, ckpt, tmp_path):
    path = rec.save(tmp_path / "map.npz")
    back = PlaceRecognizer.load(path, ckpt)
    assert back.preprocess == SubmapPreprocess() and len(back) == 3
    scan = street_scan(WORLD, 0.0)
    a, b = rec.query(scan, k=3), back.query(scan, k=3)
    assert [m.entry for m in a] == [m.entry for m in b]
    np.testing.assert_allclose([m.distance for m in a], [m.distance for m in b], atol=1e-6)
    # The stored preprocessing is used, not the default: a 10 m crop changes the submap.
    narrow = PlaceRecognizer.from_checkpoint(ckpt, preprocess=SubmapPreprocess(crop=10.0))
    narrow.add(scan, (0.0, 0.0))
    narrow.save(tmp_path / "narrow.npz")
    again = PlaceRecognizer.load(tmp_path / "narrow.npz", ckpt)
    assert again.preprocess.crop == 10.0
    assert again.query(scan, k=1)[0].distance == pytest.approx(0, abs=1e-5)


def test_another_checkpoint_is_refused_naming_the_index(rec, tmp_path):
    path = rec.save(tmp_path / "map.npz")
    other = make_checkpoint(tmp_path / "other.pt", 1)
    with pytest.raises(PlaceIndexError, match=rf"{path}: was built with other weights.*other.pt"):
        PlaceRecognizer.load(path, other)
    wider = make_checkpoint(
        tmp_path / "wide.pt",
        0,
        {"name": "minkloc3d", "feature_size": 32, "planes": [8, 8, 8], "voxel_size": 0.05},
    )
    with pytest.raises(PlaceIndexError, match=rf"{path}: holds descriptors of size 16.*size 32"):
        PlaceRecognizer.load(path, wider)


def test_bad_clouds_are_clear_errors(rec):
    sub = place_cloud(0, "a")
    with pytest.raises(CloudError, match="q.bin: 1 of 4096 points are NaN"):
        bad = sub.copy()
        bad[7, 1] = np.nan
        rec.query(bad, prepared=True, name="q.bin")
    with pytest.raises(CloudError, match="scan.pcd: the cloud has no points"):
        rec.query(np.zeros((0, 3)), name="scan.pcd")
    with pytest.raises(CloudError, match="scan.pcd: all 10 points are NaN"):
        rec.query(np.full((10, 3), np.nan), name="scan.pcd")
    with pytest.raises(CloudError, match="raw scan in metres"):
        rec.query(street_scan(WORLD, 0.0), prepared=True)
    with pytest.raises(CloudError, match="far.pcd: no points left within"):
        rec.query(street_scan(WORLD, 0.0) + [500.0, 0, 0], name="far.pcd")
    with pytest.raises(CloudError, match=r"expected \(n, 3\) points"):
        rec.query(np.zeros((5, 4)))


def test_an_empty_database_and_an_index_without_preprocessing(ckpt, tmp_path):
    r = PlaceRecognizer.from_checkpoint(ckpt)
    path = r.save(tmp_path / "empty.npz")
    with pytest.raises(PlaceIndexError, match=rf"{path}: the database is empty"):
        PlaceRecognizer.load(path, ckpt).query(place_cloud(0, "a"), prepared=True)
    model = read_checkpoint(ckpt).build_model()
    index = PlaceIndex(
        16,
        model_hash=read_checkpoint(ckpt).model_hash,
        checkpoint_hash=read_checkpoint(ckpt).hash,
        preprocess=None,
    )
    index.add(np.zeros((1, 16)), np.zeros((1, 2)))
    bare = PlaceRecognizer(model, index)
    with pytest.raises(CloudError, match="records no preprocessing for raw scans"):
        bare.query(street_scan(WORLD, 0.0))


def test_a_match_threshold_tells_known_places_from_unknown_ones(rec, tmp_path, ckpt):
    at40, elsewhere = street_scan(WORLD, 40.0), street_scan(WORLD, 20.0)  # 20 m: not a place
    d_self = rec.query(at40, k=1)[0].distance
    d_other = rec.query(elsewhere, k=1)[0].distance
    assert d_self < 1e-4 < d_other
    with pytest.raises(PlaceIndexError, match="no match threshold, so no way to tell"):
        rec.recognise(at40)
    assert rec.query(at40, k=1)[0].known is None  # no threshold: no verdict
    limit = d_other / 2
    assert rec.recognise(at40, threshold=limit).entry == 1
    assert rec.recognise(elsewhere, threshold=limit) is None  # not a known place
    # Stored in the index, it travels with the file.
    rec.index.set_threshold(limit, "set by a test")
    path = rec.save(tmp_path / "map.npz")
    back = PlaceRecognizer.load(path, ckpt)
    assert back.index.threshold == limit and back.index.threshold_source == "set by a test"
    matches = back.query(elsewhere, k=3)
    assert [m.known for m in matches] == [m.distance <= limit for m in matches]
    assert not matches[0].known and matches[0].to_dict()["known"] is False
    assert back.recognise(at40).meta.timestamp == 40
    assert back.query(elsewhere, k=1, threshold=2 * d_other)[0].known  # an override
    for bad in (-1.0, float("nan"), "0.5"):
        with pytest.raises(ValueError, match="match threshold"):
            back.index.set_threshold(bad)
    rec.index.set_threshold(None)


def test_a_nearly_empty_scan_is_refused(rec):
    few = np.array([[1.0, 2.0, 3.0], [2.0, 1.0, 2.5]])  # two points above a plain ground
    ground = np.c_[np.random.default_rng(0).uniform(-20, 20, (3000, 2)), np.full(3000, -1.8)]
    with pytest.raises(CloudError, match=r"sparse.pcd: only 2 points left .* min_points = 512"):
        rec.query(np.concatenate([ground, few]), name="sparse.pcd")
