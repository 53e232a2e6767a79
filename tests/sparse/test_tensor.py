"""SparseTensor's per-cloud segment operations and dense conversion, against per-cloud loops."""

from __future__ import annotations

import torch

from tests.sparse.helpers import random_batch
from transloc3d.sparse import SparseConv3d, SparseTensor, maps, sparse_conv


def _per_cloud(x: SparseTensor, fn):
    return torch.stack([fn(x.feats[x.batch_index == b]) for b in range(x.batch_size)])


def test_segment_reductions_match_per_cloud_loops():
    x = random_batch(seed=1)
    torch.testing.assert_close(x.segment_sum(), _per_cloud(x, lambda f: f.sum(0)))
    torch.testing.assert_close(x.segment_mean(), _per_cloud(x, lambda f: f.mean(0)))
    torch.testing.assert_close(x.segment_max(), _per_cloud(x, lambda f: f.amax(0)))
    soft = x.segment_softmax()
    for b in range(x.batch_size):
        m = x.batch_index == b
        torch.testing.assert_close(soft[m], torch.softmax(x.feats[m], 0))
    pos = x.feats.abs()
    norm = x.segment_normalize(pos)
    for b in range(x.batch_size):
        m = x.batch_index == b
        torch.testing.assert_close(norm[m], pos[m] / (1e-9 + pos[m].sum(0)))
    parts = x.split()
    assert [len(p) for p in parts] == x.batch_counts.tolist()
    for b, p in enumerate(parts):
        torch.testing.assert_close(p, x.feats[x.batch_index == b])


def test_dense_round_trip():
    x = random_batch(seed=2, stride=2)
    dense, origin = x.to_dense()
    assert dense.shape[:2] == (x.batch_size, x.num_channels)
    y = SparseTensor.from_dense(dense, origin, stride=2)
    got = {tuple(c): f for c, f in zip(y.coords.tolist(), y.feats)}
    for c, f in zip(x.coords.tolist(), x.feats):
        torch.testing.assert_close(got[tuple(c)], f)
    assert len(got) == len(x)


def test_replace_shares_coordinates_and_maps():
    x = random_batch(seed=3).to(torch.float32)
    y = x.replace(x.feats * 2)
    assert y.cset is x.cset
    SparseConv3d(3, 3, 3)(x)
    assert maps.submanifold_map(y.cset, 3, 1) is maps.submanifold_map(x.cset, 3, 1)


def test_gradients_match_finite_differences():
    x = random_batch(seed=4, sizes=(12, 1, 5), box=3, channels=2)
    for k, s in ((3, 1), (2, 2), (3, 2)):
        conv = SparseConv3d(2, 3, k, stride=s).double()
        _, layer_map = conv.kernel_map(x)  # the dense neighbour table for (3, 1)
        kmap = maps.submanifold_map(x.cset, k, 1) if s == 1 else layer_map
        feats = x.feats.clone().requires_grad_(True)
        weight = conv.weight.detach().clone().requires_grad_(True)
        bias = torch.randn(3, dtype=torch.float64, requires_grad=True)
        for m, method in ((kmap, "pairs"), (kmap, "columns"), (layer_map, None)):
            assert torch.autograd.gradcheck(
                lambda f, w, b, m=m, how=method: sparse_conv(f, w, m, how, bias=b),
                (feats, weight, bias),
            )


def _ordered(x: SparseTensor) -> SparseTensor:
    """The same clouds with every cloud's rows contiguous and in batch order."""
    order = torch.argsort(x.batch_index, stable=True)
    return SparseTensor(x.coords[order], x.feats[order], stride=x.stride)


def test_cloud_starts_only_for_contiguous_clouds():
    shuffled = random_batch(seed=5)
    assert shuffled.cloud_starts() is None
    x = _ordered(shuffled)
    counts = x.batch_counts
    assert torch.equal(x.cloud_starts(), torch.cumsum(counts, 0) - counts)


def test_segment_sums_of_ordered_rows_match_per_cloud_loops():
    """Contiguous clouds take the one-bag-per-cloud path; sums, means and their gradients
    equal the per-cloud loops (and the shuffled batch's index_add_ path)."""
    shuffled = random_batch(seed=6)
    x = _ordered(shuffled)
    torch.testing.assert_close(x.segment_sum(), _per_cloud(x, lambda f: f.sum(0)))
    torch.testing.assert_close(x.segment_mean(), _per_cloud(x, lambda f: f.mean(0)))
    torch.testing.assert_close(x.segment_sum(), shuffled.segment_sum())
    three_d = x.feats.view(len(x), 3, 1).expand(-1, 3, 2)  # not 2-D: the index_add_ path
    torch.testing.assert_close(
        x.segment_sum(three_d), _per_cloud(x, lambda f: f.sum(0))[..., None].expand(-1, 3, 2)
    )
    f = x.feats.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: x.segment_sum(v), (f,))


def test_scale_clouds_matches_the_broadcast_product():
    shuffled = random_batch(seed=7)
    x = _ordered(shuffled)
    per_cloud = torch.rand(x.batch_size, x.num_channels, dtype=x.dtype)
    for t in (x, shuffled):
        expected = t.feats * per_cloud[t.batch_index]
        with torch.no_grad():
            torch.testing.assert_close(t.scale_clouds(per_cloud), expected, rtol=0, atol=0)
        torch.testing.assert_close(t.scale_clouds(per_cloud), expected, rtol=0, atol=0)
    f = x.feats.clone().requires_grad_(True)
    w = per_cloud.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: x.replace(a).scale_clouds(b), (f, w))
