"""A process of the distributed tests: one training step, its loss and gradients saved."""

from __future__ import annotations

import os

import torch


def one_step(rank: int, world: int, port: int, cfg, out_dir: str, result: str) -> None:
    """Run the first step of ``cfg`` as rank ``rank`` of ``world`` and save (loss, grads)."""
    from transloc3d.train.trainer import Trainer

    if world > 1:
        os.environ.update(
            MASTER_ADDR="127.0.0.1",
            MASTER_PORT=str(port),
            RANK=str(rank),
            WORLD_SIZE=str(world),
            LOCAL_RANK=str(rank),
        )
    trainer = Trainer(cfg, out_dir, progress=False)
    sb, _ = next(trainer.load_batches(trainer.epoch_batches(0), 0))
    rec = trainer.train_step(sb)
    grads = {n: p.grad.detach().clone() for n, p in trainer.net.named_parameters()}
    if rank == 0:
        torch.save({"loss": rec.loss, "grads": grads, "batch": len(sb.indices)}, result)
    from transloc3d.train.distributed import shutdown_distributed

    shutdown_distributed()
