"""TransLoc3D's adaptive receptive field (ARF) module with point-wise reweighting."""

from __future__ import annotations

import torch
from torch import nn

from transloc3d.errors import InputError
from transloc3d.modules.eca import ECA
from transloc3d.sparse import (
    BatchNorm,
    ReLU,
    SparseConv3d,
    SparseSequential,
    SparseTensor,
    prepare_kernel_maps,
)

#: Kernel sizes of the stacked convolutions of each branch, in order (receptive fields 1, 3, 5,
#: 7, 9 and 11 voxels). The first five are the paper's; the sixth (for the 6-branch ablation)
#: continues the pattern with one more 3^3 convolution.
STACKED_BRANCHES: tuple[tuple[int, ...], ...] = (
    (),
    (1, 3),
    (3, 3),
    (1, 5, 3),
    (1, 5, 5),
    (1, 5, 5, 3),
)
MAX_BRANCHES = len(STACKED_BRANCHES)


def branch_layers(index: int, dilated: bool = False) -> list[tuple[int, int]]:
    """(kernel size, dilation) of every convolution of branch ``index``.

    Dilated variant (the paper's appendix ablation, SK-Net style): branch i > 0 is a 1^3
    convolution then one 3^3 convolution of dilation i, the same receptive field (2i + 1) as
    the stacked branch.
    """
    if not 0 <= index < MAX_BRANCHES:
        raise InputError(f"branch index must lie in [0, {MAX_BRANCHES - 1}], got {index}")
    if dilated:
        return [] if index == 0 else [(1, 1), (3, index)]
    return [(k, 1) for k in STACKED_BRANCHES[index]]


def conv_bn(channels: int, layers: list[tuple[int, int]]) -> nn.Module:
    """Convolutions, each followed by BN, with ReLU between them but not after the last BN;
    the identity when ``layers`` is empty."""
    mods: list[nn.Module] = []
    for i, (k, dil) in enumerate(layers):
        if i:
            mods.append(ReLU(inplace=True))
        mods += [SparseConv3d(channels, channels, k, dilation=dil), BatchNorm(channels)]
    return SparseSequential(*mods) if mods else nn.Identity()


class AdaptiveReceptiveField(nn.Module):
    """Parallel convolution branches of growing receptive field, fused per voxel and channel.

    Each branch output ``x_i`` is (optionally) ECA-weighted. With point-wise reweighting:
    ``T = sum_i delta_i(x_i)`` (delta_i: 1^3 conv, BN, ReLU, 1^3 conv, BN), ``phi``: 1^3 conv to
    ``branches * C`` channels and BN, a softmax over the branches for every voxel and channel,
    and the output ``sum_i w_i * x_i``. Without it (ablation): the branch outputs are
    concatenated and a 1^3 convolution brings them back to C channels.
    """

    def __init__(
        self,
        channels: int,
        branches: int = 5,
        eca: bool = True,
        reweighting: bool = True,
        dilated: bool = False,
    ):
        super().__init__()
        if not 1 <= branches <= MAX_BRANCHES:
            raise InputError(f"branches must lie in [1, {MAX_BRANCHES}], got {branches}")
        self.channels = channels
        self.num_branches = branches
        self.branches = nn.ModuleList(
            conv_bn(channels, branch_layers(i, dilated)) for i in range(branches)
        )
        self.eca = nn.ModuleList(ECA(channels) for _ in range(branches)) if eca else None
        if reweighting:
            self.delta = nn.ModuleList(conv_bn(channels, [(1, 1), (1, 1)]) for _ in range(branches))
            self.phi = SparseSequential(
                SparseConv3d(channels, branches * channels, 1), BatchNorm(branches * channels)
            )
            self.fuse = None
        else:
            self.delta = self.phi = None
            self.fuse = SparseConv3d(branches * channels, channels, 1)

    def branch_outputs(self, x: SparseTensor) -> list[SparseTensor]:
        """The (ECA-weighted) output of every branch."""
        prepare_kernel_maps(x, self.branches)
        outs = [branch(x) for branch in self.branches]
        if self.eca is not None:
            outs = [eca(o) for eca, o in zip(self.eca, outs, strict=True)]
        return outs

    def branch_logits(self, outs: list[SparseTensor]) -> torch.Tensor:
        """(N, branches, C) logits of the fusion weights."""
        t = outs[0].replace(sum(d(o).feats for d, o in zip(self.delta, outs, strict=True)))
        return self.phi(t).feats.view(len(t), self.num_branches, self.channels)

    def branch_weights(self, outs: list[SparseTensor]) -> torch.Tensor:
        """(N, branches, C) fusion weights, summing to 1 over the branches."""
        return torch.softmax(self.branch_logits(outs), dim=1)

    def forward(
        self, x: SparseTensor, return_weights: bool = False
    ) -> SparseTensor | tuple[SparseTensor, torch.Tensor | None]:
        """Fused features; with ``return_weights`` also the (N, branches, C) weights (``None``
        without point-wise reweighting)."""
        outs = self.branch_outputs(x)
        if self.fuse is not None:
            y = self.fuse(x.replace(torch.cat([o.feats for o in outs], 1)))
            return (y, None) if return_weights else y
        logits = self.branch_logits(outs)
        if torch.is_grad_enabled():
            # For autograd: one softmax, and the branches' weights by unbind, whose backward
            # stacks their gradients once. Indexing e[:, i] costs a full-size zero tensor and
            # an accumulation per branch in the backward pass, and in-place ops on the logits'
            # view a copy of the slices (docs/models.md, Design notes).
            w = torch.softmax(logits, dim=1)
            ws = w.unbind(1)
            acc = ws[0] * outs[0].feats
            for i in range(1, self.num_branches):
                acc = torch.addcmul(acc, ws[i], outs[i].feats)
            y = x.replace(acc)
            return (y, w) if return_weights else y
        # softmax(l) . x == (sum_i e_i x_i) / sum_i e_i with e = exp(l - max l): the weighted sum
        # accumulates branch by branch and divides once, instead of a softmax over a strided
        # axis, a stack of the branch outputs and a product as large as both. In place: the
        # logits serve nothing else.
        e = logits.sub_(logits.detach().amax(1, keepdim=True)).exp_()
        total = e.sum(1)
        acc = e[:, 0] * outs[0].feats
        for i in range(1, self.num_branches):
            acc.addcmul_(e[:, i], outs[i].feats)
        y = x.replace(acc.div_(total))
        if return_weights:
            return y, e / total.unsqueeze(1)
        return y
