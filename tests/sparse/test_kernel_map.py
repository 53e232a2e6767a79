"""Kernel-map internals: sort keys, flat maps (groups as views), grids shared between kernels."""

from __future__ import annotations

import pytest
import torch

from tests.sparse.helpers import random_batch
from transloc3d.sparse import SparseConv3d, SparseTensor, grid, maps, schedule, search, sorting
from transloc3d.sparse.kernel_map import KernelMap


def _pairs(kmap: KernelMap) -> set[tuple[int, int, int]]:
    return {(w, int(p), int(q)) for w, i, o in kmap.groups() for p, q in zip(i, o)}


@pytest.mark.parametrize("n_rows", [1, 2, 300, 1 << 16, (1 << 16) + 1, 70000])
@pytest.mark.parametrize("size", [5000, sorting.NUMPY_SORT_BELOW + 3])
def test_stable_argsort_equals_an_int64_stable_sort(n_rows, size):
    # Both the numpy path (small int16 sorts) and torch's radix path, at both key widths.
    g = torch.Generator().manual_seed(n_rows)
    rows = torch.randint(0, n_rows, (size,), generator=g)
    rows[:2] = torch.tensor([0, n_rows - 1])  # both ends of the range
    order = sorting.stable_argsort(rows, n_rows)
    assert order.dtype == torch.int64
    assert torch.equal(order, torch.argsort(rows, stable=True))


def _storage(t: torch.Tensor) -> int:
    return t.untyped_storage().data_ptr()


def test_flat_maps_keep_groups_and_couples_as_views():
    x = random_batch(seed=31)
    kmap = maps.submanifold_map(x.cset, 3, 1)
    rows_in, rows_out, starts = kmap.flat
    assert starts[-1] == rows_in.numel() == sum(i.numel() for _, i, _ in kmap.pairs)
    for (_, i, o), a in zip(kmap.pairs, starts, strict=False):
        assert _storage(i) == _storage(rows_in) and _storage(o) == _storage(rows_out)
        assert torch.equal(i, rows_in[a : a + i.numel()])
    # Groups that fit one piece: the schedule's rows are views of the flat rows, a couple's
    # two groups side by side.
    (run,) = kmap.schedule(2, 1 << 20, 1 << 20)
    assert _storage(run.rows_in) == _storage(rows_in)
    assert _storage(run.rows_out) == _storage(rows_out)
    for c, (_, m, a, r, first, ri, ro) in enumerate(run.steps):
        (_, ia, oa), (_, ib, ob) = kmap.pairs[2 * c], kmap.pairs[2 * c + 1]
        assert m == 2 and first and r == ia.numel()
        assert torch.equal(ri, torch.cat([ia, ib])) and torch.equal(ro, torch.cat([oa, ob]))
        assert torch.equal(ri, run.rows_in[a : a + 2 * r]) and _storage(ri) == _storage(rows_in)
    # The same groups as copies (no flat layout) give the same schedules.
    copies = KernelMap(
        [(w, i.clone(), o.clone()) for w, i, o in kmap.pairs],
        kmap.n_in,
        kmap.n_out,
        kmap.identity,
        kmap.couples,
    )
    assert copies.flat is None
    for side in (1, 2):
        for limit, piece in ((5, 2), (64, 3), (1 << 19, 1 << 19)):
            for got, ref in zip(
                kmap.schedule(side, limit, piece), copies.schedule(side, limit, piece), strict=True
            ):
                assert [t[:5] for t in got.steps] == [t[:5] for t in ref.steps]
                for name in ("rows_in", "rows_out", "order", "offsets"):
                    assert torch.equal(getattr(got, name), getattr(ref, name))
    t = kmap.transposed()
    assert t.flat is not None and t.couples
    for (wt, it, ot), (w, i, o) in zip(t.pairs, kmap.pairs, strict=True):
        assert wt == w and torch.equal(it, o) and torch.equal(ot, i)


def test_small_couples_share_padded_batched_steps(monkeypatch):
    x = random_batch(seed=32, channels=4)
    kmap = maps.submanifold_map(x.cset, 5, 1)
    sizes = [kmap.pairs[g][1].numel() for g in range(0, len(kmap.pairs), 2)]
    batch = sorted(sizes)[len(sizes) // 2]  # half of the couples are small
    (run,) = kmap.schedule(2, 1 << 20, 1 << 20, batch)
    batched = [step for step in run.steps if isinstance(step.key, torch.Tensor)]
    assert batched and len(batched) < len(run.steps)
    seen = []
    for ids, m, a, r, first, ri, ro in run.steps:
        if not isinstance(ids, torch.Tensor):
            seen.append(ids)
            continue
        assert m == 2 * ids.numel() <= 2 * schedule.COUPLES_PER_STEP and first
        assert torch.equal(ri, run.rows_in[a : a + m * r])
        assert torch.equal(ro, run.rows_out[a : a + m * r])
        assert r == max(sizes[c] for c in ids.tolist()) <= batch
        for j, c in enumerate(ids.tolist()):
            for half in (0, 1):
                g, lo = 2 * c + half, a + (2 * j + half) * r
                n = kmap.pairs[g][1].numel()
                assert torch.equal(run.rows_in[lo : lo + n], kmap.pairs[g][1])
                assert torch.equal(run.rows_out[lo : lo + n], kmap.pairs[g][2])
                assert bool((run.rows_out[lo + n : lo + r] == kmap.n_out).all())
        seen += ids.tolist()
    assert sorted(seen) == list(range(len(sizes)))  # every couple exactly once
    # The plan holds every real pair once and no padding row.
    real = (run.rows_out < kmap.n_out).nonzero().squeeze(1)
    assert torch.equal(run.order.sort().values, real)
    counts = torch.bincount(run.rows_out[real], minlength=kmap.n_out)
    assert torch.equal(run.offsets, torch.cumsum(counts, 0) - counts)
    # The convolution over batched and plain steps mixed equals the one without batching, in
    # one run and in runs of a few steps (whose plain steps then skip the batched couples'
    # groups: their rows are no slice of the flat rows).
    from transloc3d.sparse import functional

    w = torch.randn(125, 4, 4, dtype=torch.float64)
    monkeypatch.setattr(functional, "BATCH_ROWS", 0)
    ref = functional.sparse_conv(x.feats, w, kmap, method="pairs")
    monkeypatch.setattr(functional, "BATCH_ROWS", batch)
    for buffer in (1 << 27, 4 * 4 * sum(sizes) * 2 // 3):
        monkeypatch.setattr(functional, "PRODUCT_BUFFER_BYTES", buffer)
        runs = kmap.schedule(2, functional._chunk_pairs(4), 1 << 20, batch)
        assert (len(runs) > 2) == (buffer < 1 << 27)
        y = functional.sparse_conv(x.feats, w, kmap, method="pairs")
        torch.testing.assert_close(y, ref)


def test_from_flat_rejects_sizes_that_do_not_cover_the_rows():
    i = torch.arange(4)
    with pytest.raises(ValueError, match="every pair"):
        KernelMap.from_flat([0, 1], i, i, [1, 2], 4, 4)
    with pytest.raises(ValueError, match="every pair"):
        KernelMap.from_flat([0], i, i, [2, 2], 4, 4)
    with pytest.raises(ValueError, match="one entry per pair"):
        KernelMap.from_flat([0, 1], i, i[:3], [2, 2], 4, 4)
    # Empty groups are dropped and the kept ones still index the right rows.
    kmap = KernelMap.from_flat([0, 1, 2], i, i.flip(0), [2, 0, 2], 4, 4)
    assert [w for w, _, _ in kmap.pairs] == [0, 2]
    assert torch.equal(kmap.group_rows(2, 1, 2), torch.tensor([1, 0]))


def test_kernels_on_one_set_share_one_grid():
    x = random_batch(seed=33)
    cset = x.cset
    for k, d in ((3, 1), (5, 1), (3, 2)):  # all fit the shared padding of 2
        kmap = maps.submanifold_map(cset, k, d)
        by_search = search.build_search(cset, cset, k, d, d * cset.stride)
        # The centre's (i, i) pairs are not stored: the identity GEMM covers them.
        assert _pairs(kmap) == {p for p in _pairs(by_search) if p[0] != kmap.identity}
    grids = [key for key in cset.cache if isinstance(key, grid.GridKey)]
    assert grids == [grid.GridKey(cset.stride, grid.SHARED_PAD)]
    maps.submanifold_map(cset, 5, 2)  # needs a padding of 4: a grid of its own
    assert sum(1 for key in cset.cache if isinstance(key, grid.GridKey)) == 2


def test_cache_keys_of_different_kinds_never_collide():
    """A stride-3 set's shared grid (unit 3, padding 2) and its table of a 3^3 kernel of
    dilation 2 carry the same numbers in their keys, and stay two entries of the cache."""
    cset = random_batch(seed=46, stride=3).cset
    table = maps.submanifold_table(cset, 3, 2)
    assert grid.GridKey(3, 2) != maps.TableKey(3, 2)
    assert isinstance(cset.cache[grid.GridKey(3, 2)], grid.Grid)
    assert cset.cache[maps.TableKey(3, 2)] is table
    kmap = maps.submanifold_map(cset, 5, 1)  # looks its pairs up in that grid
    by_search = search.build_search(cset, cset, 5, 1, 3)
    assert _pairs(kmap) == {p for p in _pairs(by_search) if p[0] != kmap.identity}
    assert maps.submanifold_table(cset, 3, 2) is table


def test_grid_refuses_a_kernel_beyond_its_padding_and_looks_up_by_z():
    x = random_batch(seed=34)
    tables = grid.Grid.make(x.cset, x.cset, 1, x.cset.stride)
    with pytest.raises(ValueError, match="padding"):
        tables.for_kernel(5, 1)
    g3 = tables.for_kernel(3, 1)
    xy = list(range(9))
    assert torch.equal(g3.lookup_by_z(xy), g3.lookup(xy).permute(2, 0, 1))


@pytest.mark.parametrize("k,d,stride", [(3, 1, 1), (5, 1, 2), (3, 2, 1), (4, 1, 1)])
def test_window_codes_find_the_pairs_of_the_whole_table(k, d, stride, monkeypatch):
    x = random_batch(seed=36 + k, stride=stride)
    tables = grid.shared_grid(x.cset, x.cset, k, d, x.cset.stride)
    xy = list(range(k * k))
    table = tables.lookup_by_z(xy).view(k, -1)
    for j, (q, rows) in enumerate(tables.hits_by_z(xy)):
        expected = (table[j] >= 0).nonzero().squeeze(1)
        assert torch.equal(q, expected) and torch.equal(rows, table[j][expected])
    # Both builders in build_grid give the same groups in the same order, equal to search's.
    by_table = grid.build_grid(x.cset, x.cset, k, d, x.cset.stride)
    monkeypatch.setattr(grid, "CODES_FROM", 0)
    by_codes = grid.build_grid(x.cset, x.cset, k, d, x.cset.stride)
    assert [w for w, _, _ in by_codes.pairs] == [w for w, _, _ in by_table.pairs]
    for (_, i, o), (_, i2, o2) in zip(by_codes.pairs, by_table.pairs, strict=True):
        assert torch.equal(i, i2) and torch.equal(o, o2)
    assert _pairs(by_codes) == _pairs(search.build_search(x.cset, x.cset, k, d, d * x.cset.stride))


def test_maps_of_isolated_voxels_have_only_the_identity():
    coords = torch.tensor([[0, 0, 0, 0], [0, 9, 9, 9], [1, 0, 0, 0]], dtype=torch.int32)
    x = SparseTensor(coords, torch.randn(3, 2, dtype=torch.float64))
    for k in (3, 5):
        kmap = maps.submanifold_map(x.cset, k, 1)
        assert kmap.pairs == [] and kmap.identity == k**3 // 2 and kmap.couples
        conv = SparseConv3d(2, 2, k).double()
        torch.testing.assert_close(conv(x).feats, x.feats @ conv.weight[k**3 // 2])


@pytest.mark.parametrize("in_stride,factor", [(1, 2), (2, 2), (1, 4), (1, 3), (3, 2)])
def test_downsample_floors_every_coordinate(in_stride, factor):
    """Power-of-two strides take the packed-key path, others divide: both floor negatives."""
    x = random_batch(seed=35 + factor, stride=in_stride)
    out, parent = x.cset.downsample(factor)
    s = in_stride * factor
    c = x.coords.to(torch.int64)
    floored = torch.cat([c[:, :1], torch.div(c[:, 1:], s, rounding_mode="floor") * s], 1)
    assert bool((c[:, 1:] < 0).any())  # negative coordinates are exercised
    assert out.stride == s
    assert torch.equal(out.coords.to(torch.int64)[parent], floored)
    assert torch.equal(torch.unique(floored, dim=0), out.coords.to(torch.int64))


@pytest.mark.parametrize("in_stride,k", [(1, 2), (2, 2), (1, 4), (1, 6), (3, 2)])
def test_block_maps_match_the_search_builder(in_stride, k):
    x = random_batch(seed=36 + k, stride=in_stride)
    out, kmap = maps.strided_map(x.cset, k, k, 1)
    assert kmap.flat is not None
    by_search = search.build_search(x.cset, out, k, 1, x.cset.stride)
    assert _pairs(kmap) == _pairs(by_search)


def test_coarse_key_mask_needs_a_power_of_two():
    from transloc3d.sparse import coords

    for bad in (0, 3, 6, 1 << 16):
        with pytest.raises(ValueError, match="power of two"):
            coords.coarse_key_mask(bad)


def _fresh_set(seed: int, stride: int = 1):
    return random_batch(seed=seed, stride=stride).cset


@pytest.mark.parametrize(
    "wide,narrow",
    [((5, 1), (3, 1)), ((5, 1), (3, 2)), ((7, 1), (5, 1)), ((7, 1), (3, 3)), ((5, 2), (3, 4))],
)
@pytest.mark.parametrize("stride", [1, 2])
def test_narrower_kernels_take_their_maps_from_a_wider_one(wide, narrow, stride):
    """With a wider map cached, a narrower kernel's map is its subset of offsets: the same
    groups, weight rows and pairs, in the same order, as a map looked up from scratch."""
    direct = maps.submanifold_map(_fresh_set(40, stride), *narrow)
    cset = _fresh_set(40, stride)
    maps.submanifold_map(cset, *wide)
    assert maps._cached_wider_map(cset, *narrow)[1:] == wide
    derived = maps.submanifold_map(cset, *narrow)
    assert derived.couples and derived.identity == direct.identity
    assert [g[0] for g in derived.pairs] == [g[0] for g in direct.pairs]
    for (_, i, o), (_, i2, o2) in zip(derived.pairs, direct.pairs, strict=True):
        assert torch.equal(i, i2) and torch.equal(o, o2)
    k, d = narrow
    by_search = search.build_search(cset, cset, k, d, d * stride)
    assert _pairs(derived) == {p for p in _pairs(by_search) if p[0] != derived.identity}


def test_only_maps_that_hold_every_offset_are_reused():
    cset = _fresh_set(41)
    maps.submanifold_map(cset, 5, 1)
    maps.submanifold_map(cset, 3, 2)
    assert maps._cached_wider_map(cset, 3, 3) is None  # reach 3 > 2
    assert maps._cached_wider_map(cset, 5, 1) is None  # the same kernel: not a wider one
    assert maps._cached_wider_map(cset, 3, 1)[1:] == (5, 1)  # (3, 2) lacks the odd offsets
    cset = _fresh_set(42)
    maps.submanifold_map(cset, 3, 2)
    assert maps._cached_wider_map(cset, 3, 1) is None


def test_isolated_voxels_derive_an_empty_map():
    cset = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 9, 9, 9]]), torch.ones(2, 1)).cset
    maps.submanifold_map(cset, 5, 1)
    kmap = maps.submanifold_map(cset, 3, 1)
    assert kmap.pairs == [] and kmap.identity == 13


def test_prepare_kernel_maps_builds_the_widest_first():
    x = random_batch(seed=43).to(torch.float32)
    x = x.replace(torch.randn(len(x), 8))
    convs = torch.nn.Sequential(
        SparseConv3d(8, 8, 1), SparseConv3d(8, 8, 3), SparseConv3d(8, 8, 5), SparseConv3d(8, 8, 3)
    )
    from transloc3d.sparse import prepare_kernel_maps

    prepare_kernel_maps(x, convs)
    keys = [k for k in x.cset.cache if isinstance(k, maps.MapKey)]
    assert keys[:2] == [maps.MapKey(5, 1, 1), maps.MapKey(3, 1, 1)]
    # The 3^3 map, taken from the 5^3 one, equals a fresh look-up.
    direct = maps.submanifold_map(random_batch(seed=43).cset, 3, 1)
    assert _pairs(maps.submanifold_map(x.cset, 3, 1)) == _pairs(direct)


def test_sets_and_maps_are_freed_without_the_garbage_collector():
    """No reference cycles between a set, its downsampled set and their kernel maps (the
    coarse set's parent and a transposed map's way back are weak): dropping the tensors frees
    them at once, instead of at the collector's next pass (eval groups piled up otherwise)."""
    import gc
    import weakref

    from transloc3d.sparse import SparseConvTranspose3d, sparse_conv

    gc.collect()
    gc.disable()
    try:
        x = random_batch(seed=44).to(torch.float32)
        down = SparseConv3d(3, 3, 2, stride=2)(x)
        assert down.cset.parent is x.cset
        up = SparseConvTranspose3d(3, 3, 2, stride=2)(down)
        assert up.cset is x.cset
        kmap = maps.submanifold_map(x.cset, 3, 1)
        t = kmap.transposed()
        assert t.transposed() is kmap and kmap.transposed() is t
        f = x.feats.detach().requires_grad_(True)
        sparse_conv(f, SparseConv3d(3, 3, 3).weight, kmap, method="pairs").sum().backward()
        refs = [weakref.ref(o) for o in (x.cset, down.cset, kmap, t)]
        del x, down, up, kmap, t, f
        assert [r() for r in refs] == [None] * 4
    finally:
        gc.enable()


def test_a_coarse_set_outliving_its_parent_forgets_it():
    x = random_batch(seed=45)
    coarse, _ = x.cset.downsample(2)
    assert coarse.parent is x.cset
    del x
    import gc

    gc.collect()
    assert coarse.parent is None
    with pytest.raises(ValueError, match="out_coords"):
        from transloc3d.sparse import SparseConvTranspose3d

        SparseConvTranspose3d(3, 3, 2, stride=2).double()(
            SparseTensor(coarse, torch.ones(len(coarse), 3, dtype=torch.float64))
        )
