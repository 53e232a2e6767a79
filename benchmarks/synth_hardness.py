"""Probe: is a synthetic preset hard? A short CPU training, then AR@1 on its test sets.

    python benchmarks/synth_hardness.py --root DIR [--model minkloc3d] [--seconds 300]

[3/6] asks that the synthetic `full` preset be hard: neither model should saturate on it when
trained on CPU. The project's training recipe is [4/6]; until it exists, this script gives a
measurement with a deliberately plain one: batches of anchor/positive pairs from the training
split, batch-hard triplet loss (margin 0.2) with the protocol's positive (< 10 m) and negative
(> 50 m) masks, Adam, for a fixed wall-clock budget. It reports AR@1 and AR@1% (PointNetVLAD
protocol, brute-force nearest neighbours over every ordered pair of test runs) before and after
training, and writes benchmarks/results/synth_hardness_<model>.json (or --out).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, write_json  # noqa: E402
from transloc3d.data.benchmark.files import read_bin
from transloc3d.data.benchmark.protocol import build_test_sets, build_training_tuples  # noqa: E402
from transloc3d.models import build_model  # noqa: E402
from transloc3d.sparse import collate  # noqa: E402
from transloc3d.utils.runtime import tune_allocator  # noqa: E402


def average_recall(model, sets, batch_size: int = 32) -> dict:
    """AR@1 and AR@1% over all ordered (database, query) run pairs, by brute force."""
    desc = [
        model.embed([torch.from_numpy(read_bin(sets.root / f)).float() for f in files], batch_size)
        for files in sets.db_files
    ]
    r1, r1p = [], []
    for d, q in sets.pairs():
        db = desc[d]
        k = max(round(len(db) / 100), 1)
        hits1 = hits1p = counted = 0
        for j, qi in enumerate(sets.query_indices[q]):
            true = sets.neighbours[(q, d)][j]
            if len(true) == 0:
                continue
            order = torch.cdist(desc[q][qi][None], db)[0].argsort()
            counted += 1
            hits1 += int(order[0].item() in set(true.tolist()))
            hits1p += int(bool(np.isin(order[:k].numpy(), true).any()))
        if counted:
            r1.append(hits1 / counted)
            r1p.append(hits1p / counted)
    return {"ar1": 100 * float(np.mean(r1)), "ar1_pct": 100 * float(np.mean(r1p)), "pairs": len(r1)}


def batches(tuples, batch_size: int, rng: np.random.Generator):
    """Anchor + one of its positives, until the batch is full (SPEC §3, simplified)."""
    anchors = [i for i in rng.permutation(len(tuples)) if len(tuples.positives[i])]
    for s in range(0, len(anchors) - batch_size // 2 + 1, batch_size // 2):
        batch = []
        for a in anchors[s : s + batch_size // 2]:
            batch += [a, int(rng.choice(tuples.positives[a]))]
        yield batch


def triplet_loss(emb: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, margin: float):
    """Batch-hard triplet loss over anchors that have a positive and a negative."""
    dist = torch.cdist(emb, emb)
    ok = pos.any(1) & neg.any(1)
    hardest_pos = (dist * pos).max(1).values
    hardest_neg = dist.masked_fill(~neg, float("inf")).min(1).values
    loss = torch.relu(hardest_pos - hardest_neg + margin)[ok]
    nonzero = loss > 0
    return (loss[nonzero].mean() if nonzero.any() else loss.sum()), int(ok.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="benchmark root (from synth)")
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--model", default="minkloc3d")
    ap.add_argument("--seconds", type=float, default=300.0, help="training wall-clock budget")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="JSON (default results/synth_hardness_<model>.json)")
    args = ap.parse_args(argv)
    tune_allocator()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    tuples = build_training_tuples(args.root, args.dataset, split="train")
    sets = build_test_sets(args.root, args.dataset)
    clouds = [torch.from_numpy(read_bin(args.root / f)).float() for f in tuples.files]
    model = build_model(args.model)
    before = average_recall(model, sets)
    print(f"untrained {args.model}: AR@1 {before['ar1']:.1f}  AR@1% {before['ar1_pct']:.1f}")

    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    model.train()
    start, steps, epochs, losses = time.perf_counter(), 0, 0, []
    while time.perf_counter() - start < args.seconds:
        for batch in batches(tuples, args.batch, rng):
            pos, neg = (torch.from_numpy(m) for m in tuples.masks(batch))
            pos.fill_diagonal_(False)
            x, _ = collate([clouds[i] for i in batch], model.config.voxel_size)
            loss, _ = triplet_loss(model(x), pos, neg, 0.2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
            losses.append(float(loss.detach()))
            if time.perf_counter() - start >= args.seconds:
                break
        epochs += 1
        print(f"epoch {epochs}: {steps} steps, mean loss {np.mean(losses[-20:]):.3f}")
    after = average_recall(model, sets)
    print(
        f"trained {args.model} ({steps} steps, {time.perf_counter() - start:.0f} s): "
        f"AR@1 {after['ar1']:.1f}  AR@1% {after['ar1_pct']:.1f}"
    )
    payload = {
        "benchmark": "synth_hardness",
        "environment": environment(torch.device("cpu")),
        "root": str(args.root),
        "dataset": args.dataset,
        "model": args.model,
        "training_submaps": len(tuples),
        "test_runs": len(sets.run_names),
        "steps": steps,
        "epochs_started": epochs,
        "seconds": args.seconds,
        "batch": args.batch,
        "lr": args.lr,
        "untrained": before,
        "trained": after,
        "final_loss": float(np.mean(losses[-20:])) if losses else None,
    }
    write_json(args.out or RESULTS / f"synth_hardness_{args.model}.json", payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
