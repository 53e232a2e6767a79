"""The positive-pair sampler and the dynamic batch size (SPEC §3)."""

import numpy as np
import pytest

from transloc3d.train.sampler import (
    PairBatchSampler,
    batch_size_sequence,
    next_batch_size,
    shard,
)


def _positives(n, rng, without=()):
    """Random symmetric positive lists; the submaps in ``without`` get none."""
    pos = [set() for _ in range(n)]
    for i in range(n):
        if i in without:
            continue
        for j in rng.choice(n, size=3, replace=False):
            if j != i and j not in without:
                pos[i].add(int(j))
                pos[j].add(i)
    return [np.array(sorted(p), dtype=np.int64) for p in pos]


def test_batch_size_sequence_and_delivered_lengths():
    sizes = batch_size_sequence(32, 1.4, 256)
    assert sizes == [32, 45, 63, 88, 123, 172, 241, 256]
    assert next_batch_size(256, 1.4, 256) == 256
    rng = np.random.default_rng(0)
    positives = _positives(3000, rng)
    delivered = []
    for bs in sizes:
        batches = PairBatchSampler(positives, bs, seed=1).epoch_batches(0)
        lengths = {len(b) for b in batches}
        assert len(lengths) == 1, lengths
        delivered.append(lengths.pop())
    assert delivered == [32, 46, 64, 88, 124, 172, 242, 256]


@pytest.mark.parametrize("bs", [8, 13, 32])
def test_batches_are_pairs_of_positives(bs):
    rng = np.random.default_rng(3)
    without = {0, 5, 17, 40}
    positives = _positives(200, rng, without)
    sampler = PairBatchSampler(positives, bs, seed=7)
    batches = sampler.epoch_batches(2)
    assert batches
    anchors_seen = set()
    for b in batches:
        assert len(b) % 2 == 0 and len(b) >= bs
        assert len(b) == bs + (bs % 2)  # pairs are added until the batch holds bs clouds
        for a, p in b.reshape(-1, 2):
            assert p in positives[a]  # every anchor's positive is in its batch
            anchors_seen.add(int(a))
    # Anchors without positives are never taken (neither as anchors nor as positives).
    flat = np.concatenate(batches)
    assert not set(flat.tolist()) & without
    # Anchors are distinct within an epoch; only positives may repeat (when none is unused).
    anchors = np.concatenate([b[0::2] for b in batches])
    assert len(set(anchors.tolist())) == len(anchors)
    # No short last batch: the unused rest is smaller than one batch.
    used = set(flat.tolist())
    eligible = [i for i in range(200) if len(positives[i])]
    assert len([i for i in eligible if i not in used]) < bs


def test_epochs_differ_and_repeat_with_the_seed():
    positives = _positives(300, np.random.default_rng(1))
    a = PairBatchSampler(positives, 16, seed=4)
    b = PairBatchSampler(positives, 16, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a.epoch_batches(3), b.epoch_batches(3)))
    assert not np.array_equal(
        np.concatenate(a.epoch_batches(0)), np.concatenate(a.epoch_batches(1))
    )


@pytest.mark.parametrize("world", [1, 2, 3, 4])
def test_shards_cover_each_batch_once(world):
    positives = _positives(400, np.random.default_rng(2))
    for batch in PairBatchSampler(positives, 46, seed=0).epoch_batches(0):
        parts = [shard(batch, r, world) for r in range(world)]
        assert np.array_equal(np.concatenate(parts), batch)
        assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_no_positive_pair_is_refused():
    empty = [np.zeros(0, dtype=np.int64) for _ in range(10)]
    with pytest.raises(ValueError, match="no submap has a positive"):
        PairBatchSampler(empty, 4)
