"""Batch-hard mining and the swap triplet loss against brute-force enumeration."""

import itertools

import numpy as np
import pytest
import torch

from transloc3d.train.loss import TripletMarginLoss
from transloc3d.train.miner import BatchHardMiner


def _brute_force(emb, pos, neg, margin, swap):
    """Enumerate every valid triplet; per anchor keep the farthest positive and the nearest
    negative (lowest index on ties), then average the non-zero losses."""
    e = emb.numpy().astype(np.float64)
    n = len(e)

    def d(i, j):
        return float(np.sqrt(((e[i] - e[j]) ** 2).sum()))

    chosen = []
    for a in range(n):
        valid = [
            (p, q)
            for p, q in itertools.product(range(n), range(n))
            if p != a and pos[a, p] and neg[a, q]
        ]
        if not valid:
            continue
        far = max(d(a, p) for p, _ in valid)
        p = min(p for p, _ in valid if d(a, p) == far)
        near = min(d(a, q) for _, q in valid)
        q = min(q for _, q in valid if d(a, q) == near)
        chosen.append((a, p, q))
    losses = []
    for a, p, q in chosen:
        dn = min(d(a, q), d(p, q)) if swap else d(a, q)
        losses.append(max(d(a, p) - dn + margin, 0.0))
    active = [x for x in losses if x > 0]
    return chosen, (sum(active) / len(active) if active else 0.0), len(active)


def _random_case(seed, n=12, dim=4, ties=False):
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(n, dim, generator=g, dtype=torch.float64)
    if ties:  # a coarse grid makes many equal distances
        emb = torch.round(emb * 2) / 2
    pos = torch.rand(n, n, generator=g) < 0.3
    pos = pos | pos.T
    neg = (torch.rand(n, n, generator=g) < 0.5) & ~pos
    neg = neg | neg.T
    neg &= ~pos
    pos.fill_diagonal_(False)
    neg.fill_diagonal_(False)
    pos[0] = False  # an anchor without positives
    pos[:, 0] = False
    neg[1] = False  # an anchor without negatives
    neg[:, 1] = False
    return emb, pos, neg


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("swap", [True, False])
@pytest.mark.parametrize("ties", [False, True])
def test_miner_and_loss_match_brute_force(seed, swap, ties):
    emb, pos, neg = _random_case(seed, ties=ties)
    chosen, loss, n_active = _brute_force(emb, pos.numpy(), neg.numpy(), 0.2, swap)
    t = BatchHardMiner()(emb, pos, neg)
    got = list(zip(t.anchors.tolist(), t.positives.tolist(), t.negatives.tolist()))
    assert got == chosen
    out = TripletMarginLoss(0.2, swap)(emb, pos, neg)
    assert out.triplets == len(chosen) and out.active == n_active
    assert float(out.loss) == pytest.approx(loss, abs=1e-12)
    assert 0 not in t.anchors.tolist() and 1 not in t.anchors.tolist()


def test_loss_is_zero_with_a_graph_when_no_triplet_is_active():
    emb = torch.tensor([[0.0, 0.0], [0.01, 0.0], [5.0, 0.0], [5.01, 0.0]], requires_grad=True)
    pos = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=torch.bool)
    neg = ~pos & ~torch.eye(4, dtype=torch.bool)
    out = TripletMarginLoss(0.2, True)(emb, pos, neg)
    assert out.triplets == 4 and out.active == 0 and float(out.loss.detach()) == 0.0
    out.loss.backward()
    assert torch.equal(emb.grad, torch.zeros_like(emb))


def test_loss_gradient_by_finite_differences():
    emb, pos, neg = _random_case(3)
    emb.requires_grad_(True)
    loss_fn = TripletMarginLoss(0.2, True)
    # Mining is fixed at the point (it is piecewise constant), so the loss is smooth around it.
    trip = BatchHardMiner()(emb, pos, neg)

    class Fixed:
        def __call__(self, e, p, n):
            return trip

    loss_fn.miner = Fixed()
    assert torch.autograd.gradcheck(lambda e: loss_fn(e, pos, neg).loss, (emb,))
