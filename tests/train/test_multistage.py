"""Multi-staged backpropagation against one pass."""

import pytest
import torch

from transloc3d.models import build_model
from transloc3d.sparse import collate
from transloc3d.train.loss import TripletMarginLoss
from transloc3d.train.multistage import chunk_slices, multistage_backward

MODEL = {"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16, "voxel_size": 0.05}


def _batch(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    clouds = [torch.rand(600, 3, generator=g) * 2 - 1 for _ in range(n)]
    pos = torch.zeros(n, n, dtype=torch.bool)
    for i in range(0, n, 2):
        pos[i, i + 1] = pos[i + 1, i] = True
    neg = ~pos & ~torch.eye(n, dtype=torch.bool)
    return clouds, pos, neg


def _grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _run(model, clouds, pos, neg, chunk):
    model.zero_grad(set_to_none=True)
    loss = TripletMarginLoss(0.2, True)

    def embed(cs):
        return model(collate(cs, model.config.voxel_size)[0])

    if chunk is None:
        out = loss(embed(clouds), pos, neg)
        out.loss.backward()
    else:
        out, _ = multistage_backward(embed, model, clouds, lambda e: loss(e, pos, neg), chunk)
    return float(out.loss.detach()), _grads(model)


def _model(train_bn: bool):
    torch.manual_seed(0)
    model = build_model(MODEL).double()
    model.train()
    if not train_bn:  # BatchNorm in eval mode: no layer couples the clouds
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
    return model


@pytest.mark.parametrize("chunk", [1, 4, 5, 12])
def test_same_gradients_as_one_pass_without_coupling(chunk):
    clouds, pos, neg = _batch()
    model = _model(train_bn=False)
    loss_a, ga = _run(model, clouds, pos, neg, None)
    loss_b, gb = _run(model, clouds, pos, neg, chunk)
    assert loss_a == pytest.approx(loss_b, abs=1e-12)
    assert ga.keys() == gb.keys() and len(ga) > 10
    for k in ga:
        assert torch.allclose(ga[k], gb[k], rtol=0, atol=1e-8), k


def test_train_mode_batchnorm_chunks_differ_and_running_stats_move_once_per_chunk():
    clouds, pos, neg = _batch()
    model = _model(train_bn=True)
    _, ga = _run(model, clouds, pos, neg, None)
    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d))
    before = bn.num_batches_tracked.item()
    _, gb = _run(model, clouds, pos, neg, 4)
    # Stage 1 puts the running statistics back: only stage 3's three chunks count.
    assert bn.num_batches_tracked.item() == before + 3
    rel = max(float((ga[k] - gb[k]).norm() / ga[k].norm().clamp_min(1e-30)) for k in ga)
    # Chunks of 4 normalise with their own statistics: a real difference, not rounding
    # (measured here: 46 % relative difference of the whole gradient, cosine 0.89).
    assert rel > 1e-4
    _, gc = _run(model, clouds, pos, neg, 12)  # one chunk is one pass
    for k in ga:
        assert torch.allclose(ga[k], gc[k], rtol=1e-6, atol=1e-9), k


def test_chunks_are_equal_in_number_on_every_rank():
    assert chunk_slices(10, 11, 4) == [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]
    assert len(chunk_slices(11, 11, 4)) == 3
    assert chunk_slices(3, 3, 32) == [[0, 1, 2]]
