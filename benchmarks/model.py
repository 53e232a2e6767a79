"""Inference and training speed of TransLoc3D and MinkLoc3D on the real submaps.

    python benchmarks/model.py            # batches 1, 16, 64 and a training step at 32 (~3 min)
    python benchmarks/model.py --quick    # batches 1 and 16, a training step at 8

For each model (the paper's configs): clouds/s end to end (quantise + forward, as
``model.embed``) and forward only (kernel maps built afresh, as for a new batch), the FLOPs of
the forward (transloc3d.models.count_flops) and the achieved FLOP/s against an fp32 GEMM peak
(a 4096^3 matmul) measured in the same run, and the peak resident memory of each measurement.
Peak memory: the process's resident high-water mark (VmHWM) is reset through
/proc/self/clear_refs before each measurement and read afterwards, so it is the peak of that
measurement (model, inputs and the Python process included; baseline reported alongside).
Where /proc cannot be reset the figure is ``ru_maxrss``, the peak of the run so far.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from transloc3d.models import build_model, count_flops
from transloc3d.sparse import collate

ROOT = Path(__file__).resolve().parents[1]
SUBMAPS = ROOT.parent / "shared" / "data" / "real_submaps"
TARGET_FRACTION = 0.35  # of the GEMM peak, TransLoc3D inference at batch 16


def _status_mib(field: str) -> float | None:
    """A memory field of /proc/self/status (VmHWM, VmRSS) in MiB, or None off Linux."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def rss_mb() -> float:
    """Peak resident memory (MiB) since the last :func:`reset_peak`."""
    peak = _status_mib("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    rss = _status_mib("VmRSS")
    return rss if rss is not None else float("nan")


def reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def gemm_peak(n: int, repeats: int) -> float:
    """Best fp32 GEMM GFLOP/s of an n^3 matmul."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def load_submaps() -> list[torch.Tensor]:
    files = sorted(SUBMAPS.glob("*.bin"))
    if not files:
        sys.exit(f"no real submaps under {SUBMAPS}")
    return [torch.from_numpy(np.fromfile(f, dtype=np.float64).reshape(-1, 3)) for f in files]


def timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_inference(model, clouds, batch, repeats, peak_gflops) -> dict:
    batch_clouds = [clouds[i % len(clouds)] for i in range(batch)]
    voxel = model.config.voxel_size
    model.eval()
    with torch.inference_mode():
        x, _ = collate(batch_clouds, voxel)
        flops = count_flops(model, x)["total"]

        def forward():
            model(collate(batch_clouds, voxel)[0])  # fresh voxels: kernel maps rebuilt

        t_collate = timed(lambda: collate(batch_clouds, voxel), repeats)
        reset_peak()
        base = current_rss_mb()
        t_total = timed(forward, repeats)
        peak = rss_mb()
    t_forward = t_total - t_collate
    return {
        "batch": batch,
        "clouds_per_s": batch / t_total,
        "forward_clouds_per_s": batch / t_forward,
        "ms_per_batch": 1e3 * t_total,
        "quantise_ms": 1e3 * t_collate,
        "gflop_per_cloud": flops / batch / 1e9,
        "gflop_per_s": flops / t_forward / 1e9,
        "fraction_of_gemm_peak": flops / t_forward / 1e9 / peak_gflops,
        "peak_rss_mib": peak,
        "rss_before_mib": base,
    }


def bench_train(model, clouds, batch, repeats) -> dict:
    """Forward, a triplet loss, backward and an Adam step on ``batch`` clouds."""
    batch_clouds = [clouds[i % len(clouds)] for i in range(batch)]
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-4)
    loss_fn = torch.nn.TripletMarginLoss(margin=0.2)

    def step():
        x, _ = collate(batch_clouds, model.config.voxel_size)
        d = model(x)
        loss = loss_fn(d, d.roll(1, 0), d.roll(2, 0))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    reset_peak()
    base = current_rss_mb()
    t = timed(step, repeats)
    return {
        "batch": batch,
        "step_s": t,
        "clouds_per_s": batch / t,
        "peak_rss_mib": rss_mb(),
        "rss_before_mib": base,
    }


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="batches 1 and 16, train batch 8")
    ap.add_argument("--models", nargs="+", default=["transloc3d", "minkloc3d"])
    ap.add_argument("--batches", type=int, nargs="+", help="inference batch sizes")
    ap.add_argument("--train-batch", type=int, help="training batch size (default 32)")
    ap.add_argument("--repeats", type=int, help="timed repeats per measurement")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "model.json")
    args = ap.parse_args(argv)
    batches = args.batches or ([1, 16] if args.quick else [1, 16, 64])
    train_batch = args.train_batch or (8 if args.quick else 32)
    repeats = args.repeats or (2 if args.quick else 3)

    torch.manual_seed(0)
    clouds = load_submaps()
    peak = gemm_peak(4096, 2 if args.quick else 3)
    print(f"fp32 GEMM peak (4096^3): {peak:.1f} GFLOP/s on {torch.get_num_threads()} threads")
    result = {
        "command": " ".join(["python", "benchmarks/model.py", *(argv or sys.argv[1:])]),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": machine(),
        "submaps": len(clouds),
        "gemm_peak_gflop_per_s": peak,
        "peak_memory_method": "VmHWM after /proc/self/clear_refs"
        if reset_peak()
        else "ru_maxrss (not reset)",
        "models": {},
    }
    for name in args.models:
        model = build_model(name)
        entry = {"parameters": sum(p.numel() for p in model.parameters()), "inference": []}
        for b in batches:
            r = bench_inference(model, clouds, b, repeats, peak)
            entry["inference"].append(r)
            print(
                f"{name:>10} batch {b:>3}: {r['clouds_per_s']:6.1f} clouds/s "
                f"(forward {r['forward_clouds_per_s']:6.1f}), "
                f"{r['gflop_per_cloud']:.2f} GFLOP/cloud, "
                f"{r['gflop_per_s']:6.1f} GFLOP/s = {100 * r['fraction_of_gemm_peak']:4.1f}% of "
                f"peak, peak RSS {r['peak_rss_mib']:.0f} MiB"
            )
        t = bench_train(model, clouds, train_batch, max(1, repeats - 1))
        entry["train"] = t
        print(
            f"{name:>10} train batch {train_batch}: {t['step_s']:.2f} s/step "
            f"({t['clouds_per_s']:.1f} clouds/s), peak RSS {t['peak_rss_mib']:.0f} MiB"
        )
        result["models"][name] = entry
    if "transloc3d" in result["models"]:
        at16 = [r for r in result["models"]["transloc3d"]["inference"] if r["batch"] == 16]
        if at16:
            frac = at16[0]["fraction_of_gemm_peak"]
            result["target"] = {
                "transloc3d_batch16_fraction_of_peak": frac,
                "required": TARGET_FRACTION,
                "met": frac >= TARGET_FRACTION,
            }
            print(f"target: {100 * frac:.1f}% of GEMM peak (need {100 * TARGET_FRACTION:.0f}%)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
