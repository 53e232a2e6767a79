"""Every block against a plain per-cloud reference on tiny inputs (float64, eval-mode BN)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from tests.models.helpers import (
    bn_eval,
    eca_reference,
    per_cloud,
    pointwise,
    random_sparse,
    randomise_batchnorm,
)
from transloc3d.modules import (
    ECA,
    AdaptiveReceptiveField,
    ExternalAttention,
    ExternalTransformer,
    GeM,
    NetVLAD,
    branch_layers,
    eca_kernel_size,
)
from transloc3d.modules.segments import cloud_spans
from transloc3d.sparse import SparseTensor


def _assert_rows_close(x: SparseTensor, got: torch.Tensor, expected: list[torch.Tensor]):
    for b, (g, e) in enumerate(zip(per_cloud(x, got), expected, strict=True)):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-9, msg=f"cloud {b}")


def _eval_block(make):
    """A freshly seeded float64 block in eval mode with random BN statistics."""
    torch.manual_seed(0)
    block = make().double().eval()
    randomise_batchnorm(block)
    return block


# -- ECA ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "channels,k", [(16, 3), (32, 3), (64, 3), (128, 5), (256, 5), (512, 5), (2048, 7)]
)
def test_eca_kernel_rule(channels, k):
    # t = int(|(log2 C + 1) / 2|), made odd by rounding up.
    t = int(abs((math.log2(channels) + 1) / 2))
    assert k == (t if t % 2 else t + 1)
    assert eca_kernel_size(channels) == k
    assert ECA(channels).conv.weight.shape == (1, 1, k)


def test_eca_matches_per_cloud_reference():
    torch.manual_seed(0)
    x = random_sparse(1, channels=64)
    eca = ECA(64).double()
    got = eca(x).feats
    _assert_rows_close(x, got, [eca_reference(r, eca.conv) for r in per_cloud(x)])


# -- ARF ---------------------------------------------------------------------------------------
def test_branch_table_is_the_spec():
    assert [[k for k, _ in branch_layers(i)] for i in range(5)] == [
        [],
        [1, 3],
        [3, 3],
        [1, 5, 3],
        [1, 5, 5],
    ]
    assert all(d == 1 for i in range(6) for _, d in branch_layers(i))
    assert branch_layers(3, dilated=True) == [(1, 1), (3, 3)]


@pytest.mark.parametrize("dilated", [False, True])
def test_branch_receptive_fields(dilated):
    """An impulse in a dense block of voxels reaches exactly the branch's receptive field:
    a (2i+1)^3 cube for stacked convs, the dilated lattice {-i, 0, i}^3 for dilated ones."""
    torch.manual_seed(0)
    arf = AdaptiveReceptiveField(2, branches=6, eca=False, dilated=dilated).double().eval()
    with torch.no_grad():  # positive weights: no cancellation can hide a reached voxel
        for p in arf.branches.parameters():
            p.abs_()
    r = 7
    axis = torch.arange(-r, r + 1)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([torch.zeros(len(grid), 1, dtype=torch.int64), grid], 1).to(torch.int32)
    feats = torch.zeros(len(grid), 2, dtype=torch.float64)
    centre = int(((grid == 0).all(1)).nonzero())
    feats[centre] = 1.0
    x = SparseTensor(coords, feats)
    for i, out in enumerate(arf.branch_outputs(x)):
        reached = grid[(out.feats.abs() > 1e-12).any(1)]
        if dilated and i > 0:
            assert set(reached.abs().unique().tolist()) == {0, i}, f"branch {i}"
        else:
            side = reached.abs().amax(0)
            assert side.tolist() == [i] * 3, f"branch {i}"
            assert len(reached) == (2 * i + 1) ** 3, f"branch {i}"


def test_branch_weights_sum_to_one_per_voxel_and_channel():
    torch.manual_seed(0)
    x = random_sparse(2, channels=8)
    arf = AdaptiveReceptiveField(8, branches=5).double()
    _, w = arf(x, return_weights=True)  # train mode: BN over the batch, still a softmax
    assert w.shape == (len(x), 5, 8)
    assert bool((w > 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(len(x), 8, dtype=torch.float64))


@pytest.mark.parametrize("grad", [True, False])
def test_arf_fusion_matches_reference(grad):
    """Given the branch outputs, the fusion written out per voxel: T = sum_i delta_i(x_i),
    softmax over branches of BN(phi T), output sum_i w_i x_i. Both fusions: with autograd
    (softmax, unbind) and without (in place)."""
    torch.manual_seed(0)
    x = random_sparse(3, channels=8)
    arf = AdaptiveReceptiveField(8, branches=4).double().eval()
    randomise_batchnorm(arf)
    outs = [o.feats for o in arf.branch_outputs(x)]
    t = 0
    for d, o in zip(arf.delta, outs, strict=True):
        h = torch.relu(bn_eval(pointwise(o, d[0]), d[1].module))
        t = t + bn_eval(pointwise(h, d[3]), d[4].module)
    logits = bn_eval(pointwise(t, arf.phi[0]), arf.phi[1].module).view(-1, 4, 8)
    w_ref = torch.exp(logits) / torch.exp(logits).sum(1, keepdim=True)
    y_ref = sum(w_ref[:, i] * outs[i] for i in range(4))
    with torch.set_grad_enabled(grad):
        y, w = arf(x, return_weights=True)
    assert y.feats.requires_grad == grad
    torch.testing.assert_close(w, w_ref.detach())
    torch.testing.assert_close(y.feats, y_ref.detach())


def test_arf_gradients_match_finite_differences():
    # The autograd fusion (softmax, unbind, addcmul) through every branch, ECA and phi.
    torch.manual_seed(0)
    x = random_sparse(2, channels=4)
    arf = AdaptiveReceptiveField(4, branches=3).double().eval()
    randomise_batchnorm(arf)
    feats = x.feats.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: arf(x.replace(v)).feats, (feats,))


def test_arf_branch_eca_is_per_cloud():
    torch.manual_seed(0)
    x = random_sparse(4, channels=8)
    arf = AdaptiveReceptiveField(8, branches=3).double().eval()
    raw = [b(x).feats for b in arf.branches]
    got = [o.feats for o in arf.branch_outputs(x)]
    for i in range(3):
        expected = [eca_reference(r, arf.eca[i].conv) for r in per_cloud(x, raw[i])]
        _assert_rows_close(x, got[i], expected)


def test_arf_without_reweighting_concatenates():
    torch.manual_seed(0)
    x = random_sparse(5, channels=8)
    arf = AdaptiveReceptiveField(8, branches=3, eca=False, reweighting=False).double().eval()
    assert arf.delta is None and arf.phi is None and arf.eca is None
    cat = torch.cat([b(x).feats for b in arf.branches], 1)
    y, w = arf(x, return_weights=True)
    assert w is None
    torch.testing.assert_close(y.feats, pointwise(cat, arf.fuse))


# -- External attention ------------------------------------------------------------------------
def _ea_reference(ea: ExternalAttention, rows: torch.Tensor) -> torch.Tensor:
    """One cloud's external attention written out head by head."""
    h = ea.heads
    d = ea.channels // h
    q = rows @ ea.query.weight.t()
    values = ea.memory.t() @ ea.value.weight.t() + ea.value.bias  # (S, C)
    heads = []
    for i in range(h):
        k = ea.memory[i * d : (i + 1) * d]  # (d, S)
        a = torch.softmax(q[:, i * d : (i + 1) * d] @ k, dim=1)  # over the S slots
        a = a / (1e-9 + a.sum(0, keepdim=True))  # over this cloud's points
        heads.append(a @ values[:, i * d : (i + 1) * d])
    f_ea = torch.cat(heads, 1)
    lbr = F.linear(f_ea - rows, ea.transform.module.weight, ea.transform.module.bias)
    return rows + torch.relu(bn_eval(lbr, ea.norm.module))


@pytest.mark.parametrize("grad", [True, False])  # the autograd and the in-place inference paths
@pytest.mark.parametrize("shuffle", [False, True])
def test_external_attention_matches_per_cloud_reference(shuffle, grad):
    ea = _eval_block(lambda: ExternalAttention(8, memory_size=5, heads=2))
    x = random_sparse(6, channels=8, shuffle=shuffle)
    with torch.set_grad_enabled(grad):
        got = ea(x).feats
    _assert_rows_close(x, got, [_ea_reference(ea, r) for r in per_cloud(x)])


@pytest.mark.parametrize("shuffle", [False, True])
def test_external_attention_gradients_match_autograd_of_the_reference(shuffle):
    """The hand-written backward of the attention core: input and every parameter's gradient
    equal autograd's through the per-cloud reference, and finite differences."""
    ea = _eval_block(lambda: ExternalAttention(8, memory_size=5, heads=2))
    x = random_sparse(6, channels=8, shuffle=shuffle)
    feats = x.feats.clone().requires_grad_(True)
    got = ea(x.replace(feats)).feats
    probe = torch.randn_like(got)
    grads = torch.autograd.grad((got * probe).sum(), [feats, *ea.parameters()])
    ref_feats = x.feats.clone().requires_grad_(True)
    order, spans = cloud_spans(x)
    rows = ref_feats if order is None else ref_feats[order]
    ref = torch.cat([_ea_reference(ea, rows[a:b]) for a, b in spans])
    target = probe if order is None else probe[order]
    ref_grads = torch.autograd.grad((ref * target).sum(), [ref_feats, *ea.parameters()])
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b)
    # gradcheck perturbs its inputs in place: the memory parameter itself is one of them.
    assert torch.autograd.gradcheck(
        lambda v, m: ea(x.replace(v)).feats, (feats, ea.memory), fast_mode=True
    )


def test_external_attention_normalises_over_each_clouds_points():
    torch.manual_seed(0)
    x = random_sparse(7, channels=8)
    ea = ExternalAttention(8, memory_size=6, heads=2).double()
    attn = ea.attention(x)  # (heads, N, S)
    assert attn.shape == (2, len(x), 6)
    for rows in per_cloud(x, attn.transpose(0, 1)):
        sums = rows.sum(0)  # every (head, slot) column sums to ~1 over the cloud
        torch.testing.assert_close(sums, torch.ones_like(sums), rtol=0, atol=1e-6)


def _lbr_reference(seq, rows: torch.Tensor) -> torch.Tensor:
    """linear_bn_relu written out: the linear map (no bias), eval BN, ReLU."""
    return torch.relu(bn_eval(rows @ seq[0].module.weight.t(), seq[1].module))


@pytest.mark.parametrize("grad", [True, False])  # the autograd and the in-place inference paths
@pytest.mark.parametrize("shuffle", [False, True])
def test_external_transformer_matches_per_cloud_reference(shuffle, grad):
    tr = _eval_block(lambda: ExternalTransformer(8, [5, 3, 4], heads=2, out_channels=6))
    x = random_sparse(8, channels=8, shuffle=shuffle)
    with torch.set_grad_enabled(grad):
        got = tr(x).feats
    expected = []
    for rows in per_cloud(x):
        ys = [_lbr_reference(tr.input, rows)]
        for layer in tr.layers:
            ys.append(_ea_reference(layer, ys[-1]))
        expected.append(_lbr_reference(tr.output, torch.cat(ys, 1)))
    _assert_rows_close(x, got, expected)


def test_external_attention_memory_init():
    ea = ExternalAttention(16, memory_size=32, heads=2)
    torch.testing.assert_close(ea.memory.norm(dim=0), torch.ones(32), rtol=0, atol=1e-5)


# -- NetVLAD and GeM ----------------------------------------------------------------------------
def _netvlad_bruteforce(nv: NetVLAD, rows: torch.Tensor) -> torch.Tensor:
    """One cloud's NetVLAD by explicit residuals (n, K, D), then the gated projection."""
    a = torch.softmax(bn_eval(rows @ nv.assign, nv.assign_norm), dim=1)  # (n, K)
    residual = rows[:, None, :] - nv.centres.t()[None]  # (n, K, D)
    v = (a[:, :, None] * residual).sum(0)  # (K, D)
    v = v / v.norm(dim=1, keepdim=True)
    flat = v.t().reshape(-1)  # dimension-major, as the reference
    flat = flat / flat.norm()
    y = bn_eval(flat @ nv.projection, nv.out_norm)
    g = nv.gating
    return y * torch.sigmoid(bn_eval(y @ g.weight, g.norm))


@pytest.mark.parametrize("shuffle", [False, True])
def test_netvlad_matches_bruteforce(shuffle):
    nv = _eval_block(lambda: NetVLAD(6, clusters=4, output_dim=5))
    x = random_sparse(8, channels=6, shuffle=shuffle)
    got = nv(x)
    expected = torch.stack([_netvlad_bruteforce(nv, r) for r in per_cloud(x)])
    torch.testing.assert_close(got, expected)


def test_netvlad_soft_assignment_rows_sum_to_one():
    x = random_sparse(9, channels=6)
    a = NetVLAD(6, clusters=4, output_dim=5).double().soft_assignment(x)
    torch.testing.assert_close(a.sum(1), torch.ones(len(x), dtype=torch.float64))


def test_gem_matches_reference():
    x = random_sparse(10, channels=5)
    gem = GeM(p=2.5).double()
    expected = [(r.clamp(min=1e-6) ** 2.5).mean(0) ** (1 / 2.5) for r in per_cloud(x)]
    torch.testing.assert_close(gem(x), torch.stack(expected))


def test_gem_gradients_match_finite_differences():
    x = random_sparse(11, channels=3)
    gem = GeM(p=2.5).double()
    feats = (x.feats.abs() + 0.1).requires_grad_(True)  # away from the clamp's kink
    assert torch.autograd.gradcheck(lambda v: gem(x.replace(v)), (feats,))
    gem(x.replace(feats)).sum().backward()
    # d/dp by central differences of the module itself.
    eps = 1e-6
    with torch.no_grad():
        gem.p.fill_(2.5 + eps)
        hi = gem(x.replace(feats)).sum()
        gem.p.fill_(2.5 - eps)
        lo = gem(x.replace(feats)).sum()
    torch.testing.assert_close(gem.p.grad, ((hi - lo) / (2 * eps)).view(1), rtol=1e-5, atol=1e-8)
