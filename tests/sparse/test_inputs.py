"""Bad input gets a clear error; quantisation and collation are exact."""

from __future__ import annotations

import pytest
import torch

from transloc3d.sparse import COORD_LIMIT, SparseConv3d, SparseTensor, collate, quantize


def test_quantize_floor_unique_and_inverse():
    pts = torch.tensor(
        [[0.004, 0.001, -0.001], [0.009, 0.0, -0.0099], [-0.011, 0.5, 0.02], [0.01, 0.0, 0.0]],
        dtype=torch.float64,
    )
    coords, inv = quantize(pts, 0.01)
    # floor: -0.001 -> -1, -0.011 -> -2; the first two points share a voxel
    assert coords.tolist() == [[-2, 50, 2], [0, 0, -1], [1, 0, 0]]
    assert inv.tolist() == [1, 1, 0, 2]
    assert torch.equal(coords[inv], torch.floor(pts / 0.01).to(torch.int32))


def test_collate_batches_clouds_with_batch_index():
    a = torch.rand(50, 3) * 2 - 1
    b = torch.rand(10, 3) * 2 - 1
    x, inverses = collate([a, b], 0.05)
    assert x.batch_size == 2
    ca, _ = quantize(a, 0.05)
    cb, _ = quantize(b, 0.05)
    assert x.batch_counts.tolist() == [len(ca), len(cb)]
    assert torch.equal(x.coords[x.batch_index == 1, 1:], cb)
    assert torch.equal(x.feats, torch.ones(len(x), 1))
    assert torch.equal(x.coords[inverses[1], 1:], torch.floor(b / 0.05).to(torch.int32))


def test_collate_mean_features():
    pts = torch.tensor([[0.001, 0.0, 0.0], [0.002, 0.0, 0.0], [0.5, 0.5, 0.5]])
    f = torch.tensor([[1.0], [3.0], [7.0]])
    x, _ = collate([pts], 0.01, feats=[f])
    assert x.feats.flatten().tolist() == [2.0, 7.0]


@pytest.mark.parametrize(
    "points,match",
    [
        (torch.empty(0, 3), "empty"),
        (torch.tensor([[0.0, float("nan"), 0.0]]), "NaN"),
        (torch.tensor([[0.0, float("inf"), 0.0], [0.0, 0.0, 0.0]]), "NaN or infinite"),
        (torch.zeros(4, 2), r"shape \(n, 3\)"),
        (torch.zeros(4, 3, dtype=torch.int64), "floating point"),
        (torch.tensor([[1e4, 0.0, 0.0]]), "hash range"),
    ],
)
def test_bad_points(points, match):
    with pytest.raises((ValueError, TypeError), match=match):
        quantize(points, 0.01)


def test_collate_names_the_bad_cloud():
    good = torch.rand(5, 3)
    with pytest.raises(ValueError, match="cloud 1"):
        collate([good, torch.tensor([[0.0, float("nan"), 0.0]])], 0.01)
    with pytest.raises(ValueError, match="at least one cloud"):
        collate([], 0.01)
    with pytest.raises(ValueError, match="voxel_size"):
        quantize(good, 0.0)


@pytest.mark.parametrize(
    "coords,match",
    [
        (torch.zeros(3, 3, dtype=torch.int32), r"shape \(N, 4\)"),
        (torch.zeros(2, 4, dtype=torch.float32), "integer dtype"),
        (torch.empty(0, 4, dtype=torch.int32), "empty"),
        (torch.tensor([[0, COORD_LIMIT + 1, 0, 0]], dtype=torch.int32), "hash range"),
        (torch.tensor([[-1, 0, 0, 0]], dtype=torch.int32), "batch indices"),
        (torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32), "duplicate"),
    ],
)
def test_bad_coords(coords, match):
    with pytest.raises((ValueError, TypeError), match=match):
        SparseTensor(coords, torch.zeros(coords.shape[0], 1))


def test_bad_features_and_stride():
    c = torch.tensor([[0, 2, 4, 6]], dtype=torch.int32)
    with pytest.raises(ValueError, match="to match the coordinates"):
        SparseTensor(c, torch.zeros(2, 1))
    with pytest.raises(TypeError, match="floating point"):
        SparseTensor(c, torch.zeros(1, 1, dtype=torch.int64))
    with pytest.raises(ValueError, match="multiples of 4"):
        SparseTensor(c, torch.zeros(1, 1), stride=4)
    x = SparseTensor(c, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="3 channels, expected 2"):
        SparseConv3d(2, 4, 3)(x)
    with pytest.raises(TypeError, match="float64 but the weight is torch.float32"):
        SparseConv3d(3, 4, 3)(x.replace(torch.zeros(1, 3, dtype=torch.float64)))
    with pytest.raises(ValueError, match="kernel_size"):
        SparseConv3d(3, 4, 0)


def test_collate_equals_quantising_each_cloud():
    g = torch.Generator().manual_seed(7)
    clouds = [torch.rand(n, 3, generator=g) * 2 - 1 for n in (300, 1, 57, 1000)]
    clouds[2] = clouds[2].double()  # mixed dtypes quantise the same
    x, inverses = collate(clouds, 0.05)
    offset = 0
    for b, pts in enumerate(clouds):
        coords, inv = quantize(pts, 0.05)
        assert torch.equal(x.coords[x.batch_index == b, 1:], coords)
        assert torch.equal(inverses[b], inv + offset)
        assert bool((x.coords[inverses[b], 0] == b).all())
        offset += len(coords)
    assert x.batch_counts.sum() == offset == len(x)


@pytest.mark.parametrize(
    "bad,match",
    [
        (torch.tensor([[0.0, float("inf"), 0.0]]), "cloud 2: .*NaN or infinite"),
        (torch.tensor([[1e4, 0.0, 0.0]]), "cloud 2: .*hash range"),
        (torch.zeros(3, 2), r"cloud 2: .*shape \(n, 3\)"),
        (torch.zeros(0, 3), "cloud 2: .*empty"),
    ],
)
def test_collate_names_the_bad_cloud_among_good_ones(bad, match):
    good = torch.rand(20, 3)
    with pytest.raises(ValueError, match=match):
        collate([good, good, bad, good], 0.01)


def test_collate_checks_features_and_cloud_count():
    pts = torch.rand(4, 3)
    with pytest.raises(ValueError, match="2 clouds but 1 feature tensors"):
        collate([pts, pts], 0.01, feats=[torch.ones(4, 1)])
    with pytest.raises(ValueError, match="cloud 1: 4 points but 3 feature rows"):
        collate([pts, pts], 0.01, feats=[torch.ones(4, 1), torch.ones(3, 1)])
    with pytest.raises(ValueError, match="at most 32768 clouds"):
        collate([pts[:1]] * 32769, 0.01)
