"""Training: the paper's recipe (sampler, miner, loss, schedule), checkpoints, DDP."""
