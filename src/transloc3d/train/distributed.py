"""Several processes with what PyTorch has: torchrun's environment, DistributedDataParallel,
differentiable collectives.

Each rank embeds its shard of the global batch; :func:`gather_embeddings` concatenates every
rank's embeddings (with their gradients), so batch-hard mining sees the whole global batch as in
the paper's 6-GPU training. Every rank then computes the same global loss L; the gather's
backward sums the ranks' gradients (W x dL/de for a rank's own embeddings) and DDP averages the
parameter gradients over the W ranks, which gives exactly dL/dtheta.

:class:`SyncBatchNorm1d` is BatchNorm with batch statistics over every rank's rows: PyTorch's
``nn.SyncBatchNorm`` runs only on GPUs, and training on CPU processes (gloo) must match a single
process as well.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    """This process's rank, the number of ranks and its local rank on the node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_by_torchrun() -> bool:
    """Whether this process was started by torchrun (RANK and WORLD_SIZE are set)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def init_distributed(device: str, backend: str = "auto") -> DistInfo:
    """Join the process group torchrun describes (no-op in a plain process)."""
    if not launched_by_torchrun():
        return DistInfo()
    info = DistInfo(
        int(os.environ["RANK"]),
        int(os.environ["WORLD_SIZE"]),
        int(os.environ.get("LOCAL_RANK", 0)),
    )
    if not dist.is_initialized():
        if backend == "auto":
            backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend)
    return info


def shutdown_distributed() -> None:
    """Leave the process group, if this process joined one."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def gather_embeddings(local: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    """Every rank's (sizes[r], D) embeddings concatenated in rank order, differentiable.

    Shards may differ in size (a batch of 46 over 4 ranks): each is padded to the largest for
    the collective and trimmed after.
    """
    if not (dist.is_available() and dist.is_initialized()) or len(sizes) == 1:
        return local
    width = max(sizes)
    pad = width - local.shape[0]
    padded = torch.cat([local, local.new_zeros(pad, *local.shape[1:])]) if pad else local
    parts = _AllGatherRows.apply(padded)
    return torch.cat([p[:n] for p, n in zip(parts, sizes, strict=True)])


class _AllGatherRows(torch.autograd.Function):
    """Every rank's equally sized tensor, stacked (world, ...), with the gradient flowing back to
    each rank's own part. Ours because torch.distributed.nn.functional.all_gather is deprecated
    for a private module; gloo has no reduce-scatter, so the backward all-reduces the whole
    (small: batch x descriptor) gradient and keeps this rank's slice."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        return torch.stack(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        # Rank r's loss depends on every part: this rank's part gets the sum over ranks. A copy:
        # the incoming gradient may be shared with other consumers.
        grad = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(grad, op=dist.ReduceOp.SUM)
        return grad[dist.get_rank()]


def gather_detached(local: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    """:func:`gather_embeddings` without a graph (for multi-staged backpropagation)."""
    if not (dist.is_available() and dist.is_initialized()) or len(sizes) == 1:
        return local
    width = max(sizes)
    padded = torch.zeros(width, *local.shape[1:], dtype=local.dtype, device=local.device)
    padded[: local.shape[0]] = local
    parts = [torch.empty_like(padded) for _ in sizes]
    dist.all_gather(parts, padded)
    return torch.cat([p[:n] for p, n in zip(parts, sizes, strict=True)])


class SyncBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over (N, C) rows whose training statistics span every rank's rows.

    Two differentiable all-reduces (sum and count, then squared deviations), so the mean and
    variance equal a single process's on the concatenated rows up to float rounding, and
    gradients flow through the statistics to every rank. In eval mode, or without a process
    group, it is plain BatchNorm1d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        if dist.get_world_size() == 1:
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        head = torch.cat([x.sum(0), x.new_tensor([float(x.shape[0])])])
        head = all_reduce(head)
        n = head[c]
        mean = head[:c] / n
        var = all_reduce(((x - mean) ** 2).sum(0)) / n
        if self.track_running_stats:
            with torch.no_grad():
                m = self.momentum if self.momentum is not None else 0.1
                count = float(n)
                unbiased = var * (count / max(count - 1.0, 1.0))
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.detach(), alpha=m)
                self.num_batches_tracked += 1
        y = (x - mean) * torch.rsqrt(var + self.eps)
        if self.affine:
            y = y * self.weight + self.bias
        return y


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every ``nn.BatchNorm1d`` in ``module`` by a :class:`SyncBatchNorm1d` holding the
    same parameters and buffers (in place; returns ``module``)."""
    for name, child in list(module.named_children()):
        if type(child) is nn.BatchNorm1d:
            sync = SyncBatchNorm1d(
                child.num_features,
                child.eps,
                child.momentum,
                child.affine,
                child.track_running_stats,
            )
            sync.load_state_dict(child.state_dict())
            sync.to(next(child.buffers()).device if list(child.buffers()) else "cpu")
            sync.train(child.training)
            setattr(module, name, sync)
        else:
            convert_sync_batchnorm(child)
    return module


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every rank (identity without a process group)."""
    if not (dist.is_available() and dist.is_initialized()):
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src)
    return box[0]


def barrier() -> None:
    """Wait for every rank (no-op in a plain process)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
