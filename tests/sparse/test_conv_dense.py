"""SparseConv3d against torch's dense conv3d on the same voxels: outputs and gradients."""

from __future__ import annotations

import pytest
import torch

from tests.sparse.helpers import dense_conv, dense_conv_transpose, random_batch
from transloc3d.sparse import (
    KernelMap,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    grid,
    maps,
    neighbors,
    schedule,
    search,
    sparse_conv,
)

CASES = [
    (k, s, d)
    for k in (1, 2, 3, 5)
    for s in (1, 2)
    for d in (1, 2)
    if not (k == 1 and d == 2)  # a 1^3 kernel has no dilation
]


@pytest.mark.parametrize("method", [None, "pairs", "columns"])
@pytest.mark.parametrize("in_stride", [1, 2])
@pytest.mark.parametrize("k,s,d", CASES)
def test_conv_matches_dense(k, s, d, in_stride, method):
    torch.manual_seed(k * 100 + s * 10 + d)
    x = random_batch(seed=k + s + d, stride=in_stride)
    conv = SparseConv3d(3, 4, k, stride=s, dilation=d).double()
    feats = x.feats.clone().requires_grad_(True)
    out_set, kmap = conv.kernel_map(x)
    if method == "pairs" and isinstance(kmap, neighbors.NeighborTable):
        # Few input channels: the layer's own map is the dense table; the pairs need theirs.
        kmap = maps.submanifold_map(x.cset, k, d)
    y = SparseTensor(out_set, sparse_conv(feats, conv.weight, kmap, method=method))
    assert y.stride == in_stride * s
    if s == 1:
        assert torch.equal(y.coords, x.coords)
    else:
        expect = torch.div(x.coords[:, 1:], in_stride * s, rounding_mode="floor") * in_stride * s
        got = {tuple(r) for r in y.coords.tolist()}
        want = {(int(b), *map(int, c)) for b, c in zip(x.coords[:, 0], expect)}
        assert got == want

    w_dense = conv.weight.detach().clone().requires_grad_(True)
    f_dense = x.feats.clone().requires_grad_(True)
    ref = dense_conv(x.replace(f_dense), w_dense, k, s, d, y.coords)
    assert_same_outputs_and_grads(y.feats, ref, (feats, conv.weight), (f_dense, w_dense))


def assert_same_outputs_and_grads(out, ref, params, ref_params, tol=1e-6):
    """Outputs equal, and the gradients of a random projection of them equal too."""
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
    probe = torch.randn_like(ref)
    (out * probe).sum().backward()
    (ref * probe).sum().backward()
    for p, q in zip(params, ref_params, strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=tol, atol=tol)


@pytest.mark.parametrize("k,d", [(2, 1), (3, 1), (2, 2)])
def test_transposed_conv_matches_dense(k, d):
    torch.manual_seed(k + d)
    x = random_batch(seed=11 * k + d)
    down = SparseConv3d(3, 3, 2, stride=2).double()
    coarse = down(x)
    up = SparseConvTranspose3d(3, 5, k, stride=2, dilation=d).double()
    feats = coarse.feats.detach().clone().requires_grad_(True)
    y = up(coarse.replace(feats))
    assert torch.equal(y.coords, x.coords) and y.stride == 1
    w_dense = up.weight.detach().clone().requires_grad_(True)
    f_dense = coarse.feats.detach().clone().requires_grad_(True)
    ref = dense_conv_transpose(coarse.replace(f_dense), w_dense, k, 2, d, x.cset)
    assert_same_outputs_and_grads(y.feats, ref, (feats, up.weight), (f_dense, w_dense))


def test_kernel_offsets_order_and_weight_shape():
    conv = SparseConv3d(2, 3, 3)
    offs = conv.kernel_offsets()
    assert conv.weight.shape == (27, 2, 3)
    assert offs.shape == (27, 3)
    assert offs[0].tolist() == [-1, -1, -1] and offs[1].tolist() == [-1, -1, 0]
    assert offs[13].tolist() == [0, 0, 0] and offs[26].tolist() == [1, 1, 1]
    assert SparseConv3d(1, 1, 2, stride=2).kernel_offsets().tolist()[1] == [0, 0, 1]


@pytest.mark.parametrize("k,s,d", [(3, 1, 1), (5, 1, 2), (3, 2, 1), (2, 1, 1)])
def test_grid_and_search_builders_agree(k, s, d):
    x = random_batch(seed=5, sizes=(60, 30, 1))
    cset = x.cset
    dst = cset if s == 1 else cset.downsample(s)[0]
    a = grid.build_grid(cset, dst, k, d, cset.stride)
    b = search.build_search(cset, dst, k, d, d * cset.stride)

    def pairs(m):
        out = set()
        for w, i, o in m.groups():
            out |= {(w, int(p), int(q)) for p, q in zip(i, o)}
        return out

    assert a is not None and pairs(a) == pairs(b)


def test_one_voxel_cloud_alone():
    x = SparseTensor(torch.tensor([[0, 5, -3, 2]], dtype=torch.int32), torch.randn(1, 2).double())
    conv = SparseConv3d(2, 2, 5).double()
    y = conv(x)
    torch.testing.assert_close(y.feats, x.feats @ conv.weight[62])


def test_kernel_map_built_once_per_coordinate_set():
    x = random_batch(seed=3).to(torch.float32)
    convs = [SparseConv3d(3, 3, 3) for _ in range(5)]
    ys = [c(x) for c in convs]
    ids = {id(maps.submanifold_map(x.cset, 3, 1))}
    assert len(ids) == 1
    assert all(y.cset is x.cset for y in ys)
    n_maps = sum(1 for key in x.cset.cache if isinstance(key, maps.MapKey))
    assert n_maps == 1
    # Two strided convs on the same voxels share the output set (needed for transposed convs).
    a, b = SparseConv3d(3, 3, 2, 2), SparseConv3d(3, 3, 2, 2)
    assert a(x).cset is b(x).cset


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("k,s,d", [(3, 1, 1), (5, 1, 2), (2, 2, 1), (3, 2, 1)])
def test_cuda_matches_cpu(k, s, d):
    """The same code on the GPU: outputs and gradients equal the CPU engine's."""
    x = random_batch(seed=k + s + d)
    conv = SparseConv3d(3, 4, k, stride=s, dilation=d).double()
    feats = x.feats.clone().requires_grad_(True)
    y = conv(x.replace(feats))
    conv_gpu = SparseConv3d(3, 4, k, stride=s, dilation=d).double().cuda()
    conv_gpu.load_state_dict(conv.state_dict())
    feats_gpu = x.feats.cuda().requires_grad_(True)
    y_gpu = conv_gpu(SparseTensor(x.coords.cuda(), feats_gpu))
    got = {tuple(c): f for c, f in zip(y_gpu.coords.cpu().tolist(), y_gpu.feats.detach().cpu())}
    for c, f in zip(y.coords.tolist(), y.feats.detach()):
        torch.testing.assert_close(got[tuple(c)], f, rtol=1e-9, atol=1e-9)
    probe = torch.randn(len(y), 4, dtype=torch.float64)
    (y.feats * probe).sum().backward()
    order = {c: i for i, c in enumerate(map(tuple, y_gpu.coords.cpu().tolist()))}
    perm = torch.tensor([order[tuple(c)] for c in y.coords.tolist()])
    probe_gpu = torch.empty_like(probe)
    probe_gpu[perm] = probe
    (y_gpu.feats * probe_gpu.cuda()).sum().backward()
    torch.testing.assert_close(conv_gpu.weight.grad.cpu(), conv.weight.grad, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("cin", [3, 8])  # the neighbour table and the pairs map
@pytest.mark.parametrize("k,s", [(3, 1), (5, 1), (3, 2)])
def test_search_fallback_matches_dense(monkeypatch, k, s, cin):
    """Coordinate ranges too large for the grid tables fall back to binary search."""
    monkeypatch.setattr(grid, "GRID_BUDGET", 16)
    x = random_batch(seed=21 + k, channels=cin)
    conv = SparseConv3d(cin, 4, k, stride=s).double()
    assert grid.build_grid(x.cset, x.cset, k, 1, 1) is None
    y = conv(x)
    ref = dense_conv(x, conv.weight.detach(), k, s, 1, y.coords)
    torch.testing.assert_close(y.feats, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("k,d,in_stride", [(3, 1, 1), (5, 1, 2), (3, 2, 1), (5, 2, 2)])
def test_grid_neighbor_table_equals_pairs_map(k, d, in_stride):
    """The windowed table built from the grid lists exactly the pairs of the pairs map."""
    x = random_batch(seed=5 * k + d, stride=in_stride)
    grid_table = maps.submanifold_table(x.cset, k, d)
    assert isinstance(grid_table, neighbors.GridNeighborTable)
    kmap = maps.submanifold_map(x.cset, k, d)
    pairs_table = kmap.neighbor_table(k**3, x.device)
    assert torch.equal(grid_table.table, pairs_table.table)
    assert grid_table.num_pairs == pairs_table.num_pairs == kmap.num_pairs
    feats = torch.randn(len(x), 3, dtype=torch.float64)
    torch.testing.assert_close(grid_table.columns(feats), pairs_table.columns(feats))
    cols = torch.randn(len(x), k**3 * 3, dtype=torch.float64)
    torch.testing.assert_close(grid_table.add_columns(cols), pairs_table.add_columns(cols))


@pytest.mark.parametrize("k,s", [(3, 1), (2, 2)])
def test_weight_gradient_without_input_gradient(k, s):
    """Data inputs need no input gradient: the weight gradient alone still matches."""
    x = random_batch(seed=7 * k + s, channels=8)
    conv = SparseConv3d(8, 4, k, stride=s).double()
    y = conv(x)  # x.feats does not require grad
    w_dense = conv.weight.detach().clone().requires_grad_(True)
    ref = dense_conv(x, w_dense, k, s, 1, y.coords)
    probe = torch.randn_like(ref)
    (y.feats * probe).sum().backward()
    (ref * probe).sum().backward()
    torch.testing.assert_close(conv.weight.grad, w_dense.grad, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("grads", ["both", "weight", "input"])
@pytest.mark.parametrize("k,s", [(3, 1), (5, 1), (3, 2), (2, 2)])
@pytest.mark.parametrize("small", ["buffer", "pieces", "both"])
def test_small_product_buffers_and_pieces_match_dense(monkeypatch, k, s, grads, small):
    """Many segment-sum runs (a product buffer of 8 rows) and groups split into pieces of 2-3
    rows (per matrix): every run and piece boundary, with and without couples (stride-1 maps
    have them, strided maps do not), still sums to the dense conv, forward and backward (both
    gradients, the weight's alone, the input's alone through the transposed map)."""
    from transloc3d.sparse import functional

    if small != "pieces":
        monkeypatch.setattr(functional, "PRODUCT_BUFFER_BYTES", 8 * 4 * 4)
    if small != "buffer":
        monkeypatch.setattr(functional, "PIECE_BYTES", 2 * 4 * 8)
    x = random_batch(seed=17 + k + s, channels=4)
    conv = SparseConv3d(4, 4, k, stride=s).double()
    out_set, kmap = (x.cset, maps.submanifold_map(x.cset, k, 1)) if s == 1 else conv.kernel_map(x)
    assert kmap.couples == (s == 1)
    piece = functional._piece_rows(x.feats, 4)
    runs = kmap.schedule(2, functional._chunk_pairs(4), piece)
    assert piece == (2 if small != "buffer" else 1 << 14)
    if small != "pieces":
        assert len(runs) > 3
    if small != "buffer":  # some group is split into pieces
        assert any(not step.first for run in runs for step in run.steps)
    need_x, need_w = grads != "weight", grads != "input"
    feats = x.feats.clone().requires_grad_(need_x)
    weight = conv.weight.detach().clone().requires_grad_(need_w)
    y = sparse_conv(feats, weight, kmap, method="pairs")
    w_dense = conv.weight.detach().clone().requires_grad_(need_w)
    f_dense = x.feats.clone().requires_grad_(need_x)
    ref = dense_conv(x.replace(f_dense), w_dense, k, s, 1, SparseTensor(out_set, y).coords)
    params = [p for p, need in ((feats, need_x), (weight, need_w)) if need]
    ref_params = [p for p, need in ((f_dense, need_x), (w_dense, need_w)) if need]
    assert_same_outputs_and_grads(y, ref, params, ref_params)


def test_submanifold_maps_pair_each_offset_with_its_mirror():
    x = random_batch(seed=23)
    for k, d in ((3, 1), (5, 2)):
        kmap = maps.submanifold_map(x.cset, k, d)
        kv = k**3
        assert kmap.couples and len(kmap.pairs) % 2 == 0
        for (wa, ia, oa), (wb, ib, ob) in zip(kmap.pairs[::2], kmap.pairs[1::2], strict=True):
            assert wb == kv - 1 - wa
            assert torch.equal(ia, ob) and torch.equal(oa, ib)
        for run in kmap.schedule(1, 7, 2):  # runs and pieces of a few rows
            for _, m, a, r, _, _, _ in run.steps:
                assert m == 2  # a step never splits a couple: both matrices, as many rows
                first, second = slice(a, a + r), slice(a + r, a + 2 * r)
                assert torch.equal(run.rows_in[first], run.rows_out[second])
                assert torch.equal(run.rows_out[first], run.rows_in[second])
        assert kmap.transposed().couples
    i = torch.arange(3)
    with pytest.raises(ValueError, match="couples"):
        KernelMap([(0, i, i), (1, i[:2], i[:2])], 3, 3, couples=True)


@pytest.mark.parametrize("k,s", [(3, 3), (5, 5), (4, 4), (3, 2), (5, 3)])
def test_kernels_as_wide_as_the_stride_match_dense(k, s):
    """An odd kernel stays centred even when it is as wide as the stride (not a 2x2x2-style
    block of children); even ones are blocks."""
    torch.manual_seed(k * 10 + s)
    x = random_batch(seed=41 + k + s)
    conv = SparseConv3d(3, 2, k, stride=s).double()
    feats = x.feats.clone().requires_grad_(True)
    y = conv(x.replace(feats))
    f_dense = x.feats.clone().requires_grad_(True)
    w_dense = conv.weight.detach().clone().requires_grad_(True)
    ref = dense_conv(x.replace(f_dense), w_dense, k, s, 1, y.coords)
    torch.testing.assert_close(y.feats, ref, rtol=1e-6, atol=1e-6)
    (y.feats * ref.detach()).sum().backward()
    (ref * ref.detach()).sum().backward()
    torch.testing.assert_close(feats.grad, f_dense.grad, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(conv.weight.grad, w_dense.grad, rtol=1e-6, atol=1e-6)


def _random_engine(trial: int, monkeypatch):
    """A seeded chooser, and the engine's buffer, piece, batching and map-builder sizes set at
    random from it (one step per run or many, split groups, batched small couples between
    plain steps, window codes, the search builder)."""
    from transloc3d.sparse import functional

    g = torch.Generator().manual_seed(trial)

    def pick(options):
        return options[int(torch.randint(len(options), (1,), generator=g))]

    monkeypatch.setattr(functional, "BATCH_ROWS", pick([0, 1, 3, 8, 512]))
    monkeypatch.setattr(functional, "PRODUCT_BUFFER_BYTES", pick([8 * 4 * 3, 1 << 10, 1 << 27]))
    monkeypatch.setattr(functional, "PIECE_BYTES", pick([2 * 4 * 3, 64 * 4, 1 << 19]))
    monkeypatch.setattr(schedule, "COUPLES_PER_STEP", pick([1, 2, 4, 7]))
    monkeypatch.setattr(grid, "CODES_FROM", pick([0, 1 << 21]))
    monkeypatch.setattr(grid, "GRID_BUDGET", pick([1 << 26, 16]))
    sizes = tuple(int(n) for n in torch.randint(1, 60, (pick([1, 2, 3, 4, 5]),), generator=g))
    return g, pick, sizes


def _check_conv(x, weight, kmap, method, k, s, d, out_coords, g):
    """Outputs and both gradients against the dense oracle, then the input gradient alone
    (the transposed map's schedule)."""
    feats = x.feats.clone().requires_grad_(True)
    w = weight.detach().clone().requires_grad_(True)
    y = sparse_conv(feats, w, kmap, method=method)
    f_dense, w_dense = x.feats.clone().requires_grad_(True), weight.detach().clone()
    w_dense.requires_grad_(True)
    ref = dense_conv(x.replace(f_dense), w_dense, k, s, d, out_coords)
    assert_same_outputs_and_grads(y, ref, [feats, w], [f_dense, w_dense])
    only_x = x.feats.clone().requires_grad_(True)
    probe = torch.randn(y.shape, dtype=torch.float64, generator=g)
    (sparse_conv(only_x, weight.detach(), kmap, method=method) * probe).sum().backward()
    f_ref = x.feats.clone().requires_grad_(True)
    (dense_conv(x.replace(f_ref), w_dense.detach(), k, s, d, out_coords) * probe).sum().backward()
    torch.testing.assert_close(only_x.grad, f_ref.grad, rtol=1e-6, atol=1e-6)
    return y


@pytest.mark.parametrize("trial", range(12))
def test_pairs_conv_matches_dense_under_random_schedules(trial, monkeypatch):
    """Submanifold maps through the pairs evaluation under random engine sizes."""
    g, pick, sizes = _random_engine(trial, monkeypatch)
    k, d = pick([3, 5]), pick([1, 2])
    x = random_batch(seed=100 + trial, sizes=sizes, box=pick([4, 7, 10]), channels=3)
    weight = torch.randn(k**3, 3, 3, dtype=torch.float64, generator=g)
    _check_conv(x, weight, maps.submanifold_map(x.cset, k, d), "pairs", k, 1, d, x.coords, g)


@pytest.mark.parametrize("trial", range(16))
def test_convs_match_dense_under_random_configurations(trial, monkeypatch):
    """Random kernel, stride, dilation, input stride, channels and evaluation under random
    engine sizes; for strided convs also the transposed conv back onto the input's voxels."""
    g, pick, sizes = _random_engine(1000 + trial, monkeypatch)
    k, s = pick([1, 2, 3, 4, 5]), pick([1, 1, 2, 3])
    d = pick([1, 2]) if k > 1 and s == 1 else 1
    c_in = pick([1, 3, 6])
    x = random_batch(200 + trial, sizes, pick([4, 7, 10]), pick([1, 2, 4]), c_in)
    conv = SparseConv3d(c_in, 3, k, stride=s, dilation=d).double()
    out_set, kmap = conv.kernel_map(x)
    method = pick([None, "pairs", "columns"])
    if method == "pairs" and isinstance(kmap, neighbors.NeighborTable):
        kmap = maps.submanifold_map(x.cset, k, d)
    y = _check_conv(x, conv.weight, kmap, method, k, s, d, out_set.coords, g)
    if s > 1 and k >= s:  # conv_transpose3d covers every fine voxel only then
        out = SparseTensor(out_set, y.detach())
        up = SparseConvTranspose3d(3, c_in, k, stride=s).double()
        z_ref = dense_conv_transpose(out, up.weight.detach(), k, s, 1, x)
        torch.testing.assert_close(up(out, out_coords=x).feats, z_ref, rtol=1e-6, atol=1e-6)
