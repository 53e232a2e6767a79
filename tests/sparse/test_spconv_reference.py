"""SparseConv3d against spconv's CPU forward (same input, same weights).

spconv is an independent, compiled implementation of the same operator; its CPU wheel runs the
forward pass only. It is a test extra, so CI runs this comparison; elsewhere it is skipped.
"""

from __future__ import annotations

import pytest
import torch

from tests.sparse.helpers import random_batch
from transloc3d.sparse import SparseConv3d, SparseTensor, collate

spconv = pytest.importorskip("spconv.pytorch")


@pytest.fixture(autouse=True)
def one_thread():
    """spconv 2.3.8's CPU scatter-add races with more than one thread (its output changes from
    run to run, by up to ~1.0 on unit features: see benchmarks/sparse_conv.py); the reference
    must be deterministic, so these comparisons run it on one thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _to_spconv(x: SparseTensor, shift: torch.Tensor):
    """spconv wants non-negative indices in units of the tensor stride."""
    c = x.coords.to(torch.int64).clone()
    c[:, 1:] = torch.div(c[:, 1:] - shift, x.stride, rounding_mode="floor")
    shape = (c[:, 1:].max(0).values + 2).tolist()
    return spconv.SparseConvTensor(x.feats, c.to(torch.int32), shape, x.batch_size)


def _rows_by_coord(coords: torch.Tensor, feats: torch.Tensor) -> dict:
    return {tuple(c): f for c, f in zip(coords.tolist(), feats)}


def _compare(ours: SparseTensor, ref, shift: torch.Tensor):
    ref_coords = ref.indices.to(torch.int64).clone()
    ref_coords[:, 1:] = ref_coords[:, 1:] * ours.stride + shift
    got = _rows_by_coord(ours.coords.to(torch.int64), ours.feats)
    want = _rows_by_coord(ref_coords, ref.features)
    assert got.keys() == want.keys()
    keys = sorted(got)
    torch.testing.assert_close(
        torch.stack([got[k] for k in keys]),
        torch.stack([want[k] for k in keys]),
        rtol=1e-4,
        atol=1e-4,
    )


def _spconv_weight(weight: torch.Tensor, k: int) -> torch.Tensor:
    """(k^3, Cin, Cout) -> spconv's (Cout, k, k, k, Cin), offsets x slowest, z fastest.

    spconv 2.3.8 runs 1^3 kernels through a plain mm that reads the weight's memory as
    (Cin, Cout) (``conv.py``: ``weight.view(in_channels, out_channels)``), unlike its own layout
    for larger kernels; the copy below follows what each path reads.
    """
    if k == 1:
        return weight[0].reshape(weight.shape[2], 1, 1, 1, weight.shape[1])
    return weight.permute(2, 0, 1).reshape(weight.shape[2], k, k, k, weight.shape[1]).contiguous()


@pytest.mark.parametrize("k,dilation", [(1, 1), (3, 1), (3, 2), (5, 1), (5, 2)])
def test_submanifold_matches_spconv(k, dilation):
    torch.manual_seed(k)
    x = random_batch(seed=k, channels=3).to(torch.float32)
    shift = torch.div(x.coords[:, 1:].amin(0).to(torch.int64), 2, rounding_mode="floor") * 2
    ours = SparseConv3d(3, 8, k, dilation=dilation)
    ref = spconv.SubMConv3d(3, 8, k, dilation=dilation, bias=False)
    with torch.no_grad():
        ref.weight.copy_(_spconv_weight(ours.weight, k))
        _compare(ours(x), ref(_to_spconv(x, shift)), shift)


def test_block_downsample_matches_spconv():
    x = random_batch(seed=4, channels=3).to(torch.float32)
    shift = torch.div(x.coords[:, 1:].amin(0).to(torch.int64), 2, rounding_mode="floor") * 2
    ours = SparseConv3d(3, 8, 2, stride=2)
    ref = spconv.SparseConv3d(3, 8, 2, 2, bias=False)
    with torch.no_grad():
        ref.weight.copy_(_spconv_weight(ours.weight, 2))
        _compare(ours(x), ref(_to_spconv(x, shift)), shift)


def test_real_submap_stem_matches_spconv(real_clouds):
    """The stem of the benchmark on two real LiDAR submaps: k5 stride 1, then k2 stride 2,
    then k3 / k5 stride 1 at stride 2."""
    x, _ = collate(real_clouds[:2], 0.01)
    shift = torch.div(x.coords[:, 1:].amin(0).to(torch.int64), 4, rounding_mode="floor") * 4
    torch.manual_seed(0)
    layers = [
        (SparseConv3d(1, 16, 5), spconv.SubMConv3d(1, 16, 5, bias=False), 5),
        (SparseConv3d(16, 16, 2, 2), spconv.SparseConv3d(16, 16, 2, 2, bias=False), 2),
        (SparseConv3d(16, 16, 3), spconv.SubMConv3d(16, 16, 3, bias=False), 3),
        (SparseConv3d(16, 16, 5), spconv.SubMConv3d(16, 16, 5, bias=False), 5),
    ]
    ref = _to_spconv(x, shift)
    with torch.no_grad():
        for ours_layer, ref_layer, k in layers:
            ref_layer.weight.copy_(_spconv_weight(ours_layer.weight, k))
            x = ours_layer(x)
            ref = ref_layer(ref)
            _compare(x, ref, shift)
            x = x.replace(torch.relu(x.feats))
            ref = ref.replace_feature(torch.relu(ref.features))
