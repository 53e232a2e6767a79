"""Multi-staged backpropagation: large batches in the memory of small ones.

(1) Embed the batch chunk by chunk without a graph; (2) compute the loss on the embeddings and
its gradient with respect to them; (3) per chunk, run forward again with a graph and backpropagate
that gradient. Peak memory is that of one chunk, whatever the batch, and the loss is free to
couple every cloud of the batch (batch-hard mining, ranking losses). The gradients equal one
pass's exactly when no layer couples the clouds of a chunk to each other; train-mode BatchNorm
does, so it normalises each chunk with that chunk's statistics (as in MinkLoc3Dv2) - in stage 1
and stage 3 alike, so stage 3 reproduces stage 1's embeddings. The running statistics are put
back after stage 1, so that they move once per chunk, in stage 3.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

import numpy as np
import torch

from transloc3d.train import distributed as D


def chunk_slices(n: int, largest_shard: int, chunk_size: int) -> list[list[int]]:
    """Rows of each chunk of a shard of ``n`` clouds; every rank makes the same number of
    chunks (from the largest shard), so that synchronised BatchNorm meets in each."""
    n_chunks = max(1, math.ceil(largest_shard / chunk_size))
    return [c.tolist() for c in np.array_split(np.arange(n), n_chunks)]


def _bn_buffers(model: torch.nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [
        (b, b.detach().clone())
        for m in model.modules()
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
        for b in m.buffers()
    ]


def multistage_backward(
    embed: Callable[[list], torch.Tensor],
    model: torch.nn.Module,
    clouds: list,
    loss_fn: Callable,
    chunk_size: int,
    *,
    sizes: list[int] | None = None,
    rank: int = 0,
    scale: Callable = lambda loss: loss,
    no_sync: Callable = contextlib.nullcontext,
    sync: Callable = lambda: None,
):
    """Accumulate into ``model``'s ``.grad`` the gradient of ``loss_fn(embeddings)`` over the
    global batch, one chunk of this rank's ``clouds`` at a time; returns ``(loss output,
    times)``. ``embed(list of clouds)`` is the forward; ``sizes`` the shard size of every rank
    (None: one process); ``no_sync()`` DDP's context for all chunks but the last."""
    import time

    t0 = time.perf_counter()
    sizes = sizes or [len(clouds)]
    world = len(sizes)
    chunks = chunk_slices(len(clouds), max(sizes), chunk_size)
    saved = _bn_buffers(model)
    with torch.no_grad():
        local = torch.cat([embed([clouds[i] for i in c]) for c in chunks if c])
    for buf, copy in saved:
        buf.copy_(copy)
    emb = D.gather_detached(local, sizes).requires_grad_(True)
    sync()
    t_fwd = time.perf_counter()
    out = loss_fn(emb)
    (grad,) = torch.autograd.grad(scale(out.loss), emb)
    start = sum(sizes[:rank])
    # x world: DDP averages over the ranks what must be summed (see gather_embeddings).
    grad = grad[start : start + sizes[rank]] * world
    t_loss = time.perf_counter()
    for k, c in enumerate(chunks):
        if not c:
            continue
        with no_sync() if k < len(chunks) - 1 else contextlib.nullcontext():
            embed([clouds[i] for i in c]).backward(grad[c[0] : c[-1] + 1])
    sync()
    t_bwd = time.perf_counter()
    return out, {"forward": t_fwd - t0, "loss": t_loss - t_fwd, "backward": t_bwd - t_loss}
