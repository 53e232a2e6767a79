"""Benchmark of the sparse convolution engine on real LiDAR submaps, against spconv.

    python benchmarks/sparse_conv.py [--quick] [--device cpu|cuda] [--out FILE]

For batches of 1, 8 and 32 real submaps voxelised at 0.01 it times the stem's own convolutions
(conv0: k5 stride 1, 1 -> 64; conv1: k2 stride 2, 64 -> 64) and the 64 -> 64 k3 and k5 stride-1
convolutions on the stem's stride-2 voxels: kernel-map build, forward (map included, and with the
map cached), forward + backward, peak memory (on CPUs each row in a fresh process, after one
warm-up call), achieved GFLOP/s on the pairs computed against the fp32 GEMM peak measured in the
same run (read before each batch size and after the last; the highest reading counts), and
spconv's forward time (its kernel map included) in the same run. Results go to
benchmarks/results/sparse_conv[_DEVICE].json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    RESULTS,
    PeakReadings,
    batch_of,
    environment,
    load_real_submaps,
    memory_in_child,
    peak_memory_mib,
    set_pct_of_peak,
    time_reps,
    timeit,
    write_json,
)
from transloc3d.sparse import SparseConv3d, SparseTensor, collate, functional  # noqa: E402
from transloc3d.utils.runtime import exact_rss_mode, tune_allocator  # noqa: E402

try:
    import spconv.pytorch as spconv
except ImportError:  # the comparison is optional: spconv is a test extra
    spconv = None

LAYERS = {
    # name: (kernel, stride, in channels, runs on the stem's stride-2 voxels)
    "conv0_k5_s1_1to64": (5, 1, 1, False),
    "conv1_k2_s2": (2, 2, 64, False),
    "k3_s1": (3, 1, 64, True),
    "k5_s1": (5, 1, 64, True),
}
C = 64


def _fresh(x: SparseTensor) -> SparseTensor:
    """The same voxels with an empty kernel-map cache, so the next conv builds its map."""
    x.cset.cache.clear()
    return x


def _spconv_input(x: SparseTensor, shift: torch.Tensor):
    c = x.coords.to(torch.int64).clone()
    c[:, 1:] = torch.div(c[:, 1:] - shift, x.stride, rounding_mode="floor")
    shape = (c[:, 1:].max(0).values + 2).tolist()
    return spconv.SparseConvTensor(x.feats, c.to(torch.int32), shape, x.batch_size)


def _spconv_layer(k: int, s: int, cin: int, device):
    if s == 1:
        layer = spconv.SubMConv3d(cin, C, k, bias=False)
    else:
        layer = spconv.SparseConv3d(cin, C, k, s, bias=False)
    return layer.to(device)


#: The GFLOP/s fields of a row and the percentages of the GEMM peak they give.
PCT_FIELDS = {
    "forward_gflops": "forward_pct_of_gemm_peak",
    "forward_backward_gflops": "forward_backward_pct_of_gemm_peak",
    "forward_backward_gflops_best_rep": "forward_backward_pct_of_gemm_peak_best_rep",
}


def set_pct(row: dict, peak: float) -> None:
    """The row's shares of the GEMM peak, and the time its GEMMs would take at the peak."""
    set_pct_of_peak(row, peak, PCT_FIELDS)
    flops = 2 * row["pairs"] * row["in_channels"] * row["out_channels"]
    row["forward_gemms_at_peak_ms"] = flops / (peak * 1e9) * 1e3


def layer_case(name, x_stem, x_s2, device):
    """The layer ``name`` on its input (random features from a fixed seed) and the calls that
    the row times: map build, forward with the map built inside, forward on the cached map,
    forward + backward (cached map). Returns (row stub, input, layer, calls, FLOPs fwd, bwd)."""
    k, s, cin, on_s2 = LAYERS[name]
    x = x_s2 if on_s2 else x_stem
    g = torch.Generator(device="cpu").manual_seed(0)
    feats = torch.randn(len(x), cin, generator=g).to(device) if cin > 1 else x.feats
    x = x.replace(feats)
    torch.manual_seed(0)
    conv = SparseConv3d(cin, C, k, stride=s).to(device)
    row: dict = {"layer": name, "kernel": k, "stride": s, "in_channels": cin, "out_channels": C}
    row["voxels_in"] = len(x)
    with torch.no_grad():
        _, kmap = conv.kernel_map(_fresh(x))
        y = conv(x)
    row["voxels_out"] = len(y)
    row["pairs"] = kmap.num_pairs
    row["pairs_per_output"] = kmap.num_pairs / len(y)
    flops_fwd = 2 * kmap.num_pairs * cin * C
    # The first layer's input is data: its backward needs no input gradient.
    need_x = cin > 1
    flops_bwd = flops_fwd * (2 if need_x else 1)

    def build():
        conv.kernel_map(_fresh(x))

    def fwd_with_map():
        with torch.no_grad():
            conv(_fresh(x))

    def fwd_cached():
        with torch.no_grad():
            conv(x)

    probe = torch.randn(len(y), C, generator=g).to(device)

    def fwd_bwd():
        f = x.feats.detach().requires_grad_(need_x)
        out = conv(x.replace(f))
        (out.feats * probe).sum().backward()
        conv.weight.grad = None

    calls = {"build": build, "fwd": fwd_with_map, "fwd_cached": fwd_cached, "fwd_bwd": fwd_bwd}
    if need_x:
        calls["gemm_only"] = gemm_only_call(kmap, conv.weight.detach(), device)
    return row, x, conv, calls, flops_fwd, flops_bwd


def gemm_only_call(kmap, weight: torch.Tensor, device):
    """The forward's GEMMs alone, as the forward groups them (one per offset, one batched GEMM
    per couple or per few small couples; whole groups, no L2 pieces), on operands made
    beforehand and reused by every GEMM (so they stay in cache): a lower bound on what any
    gather-GEMM-sum engine on this map spends in PyTorch's GEMMs, before a single row is
    gathered or summed."""
    c_in, c_out = weight.shape[1:]
    (run,) = kmap.schedule(2, kmap.num_pairs, 1 << 40, functional.BATCH_ROWS)
    shapes = [(m, r) for _, m, _, r, _, _, _ in run.steps]
    rows = max([m * r for m, r in shapes] + [kmap.n_out])
    g = torch.Generator(device="cpu").manual_seed(1)
    a = torch.randn(rows, c_in, generator=g).to(device)
    out = torch.empty(rows, c_out, device=device)
    w = torch.randn(max((m for m, _ in shapes), default=1), c_in, c_out, generator=g).to(device)

    def gemm_only():
        with torch.no_grad():
            for m, r in shapes:
                x, y = a[: m * r].view(m, r, c_in), out[: m * r].view(m, r, c_out)
                torch.bmm(x, w[:m], out=y)
            if kmap.identity is not None:
                torch.mm(a[: kmap.n_out], weight[kmap.identity], out=out[: kmap.n_out])

    return gemm_only


def layer_memory(calls: dict, device: torch.device) -> dict:
    """Peak memory (MiB) that one forward (map included) and one forward + backward add."""
    return {
        "peak_mem_forward_mib": peak_memory_mib(calls["fwd"], device),
        "peak_mem_forward_backward_mib": peak_memory_mib(calls["fwd_bwd"], device),
    }


def inputs(batch: int, device: torch.device):
    """The stem's input (the submaps voxelised at 0.01) and its stride-2 voxels."""
    x, _ = collate(batch_of(load_real_submaps(), batch), 0.01)
    x = x.to(device)
    with torch.no_grad():
        stem = SparseConv3d(1, C, 2, stride=2).to(device)
        x_s2 = stem(x.replace(torch.ones(len(x), 1, device=device)))
    return x, x_s2


def memory_row(name: str, batch: int) -> dict:
    """:func:`layer_memory` of one row, in this (fresh) process, after one warm-up call of each
    timed call."""
    device = torch.device("cpu")
    _, _, _, calls, _, _ = layer_case(name, *inputs(batch, device), device)
    calls["fwd"]()
    calls["fwd_bwd"]()
    return layer_memory(calls, device)


def bench_layer(name, x_stem, x_s2, device, reps, peak):
    row, x, conv, calls, flops_fwd, flops_bwd = layer_case(name, x_stem, x_s2, device)
    k, s, cin, _ = LAYERS[name]
    t_map = timeit(calls["build"], device, reps)
    t_fwd = timeit(calls["fwd"], device, reps)
    conv.kernel_map(x)
    t_fwd_c = timeit(calls["fwd_cached"], device, reps)
    fb_times = time_reps(calls["fwd_bwd"], device, reps)
    if "gemm_only" in calls:
        row["gemm_only_ms"] = timeit(calls["gemm_only"], device, reps) * 1e3
    t_fb = statistics.median(fb_times)
    row.update(
        map_ms=t_map * 1e3,
        forward_ms=t_fwd * 1e3,
        forward_cached_map_ms=t_fwd_c * 1e3,
        forward_backward_ms=t_fb * 1e3,
        forward_gflops=flops_fwd / t_fwd_c / 1e9,
        forward_backward_gflops=(flops_fwd + flops_bwd) / t_fb / 1e9,
        # The best repeat beside the median: on a shared machine the spread is the neighbours'.
        forward_backward_ms_best=min(fb_times) * 1e3,
        forward_backward_gflops_best_rep=(flops_fwd + flops_bwd) / min(fb_times) / 1e9,
        forward_gflops_map_included=flops_fwd / t_fwd / 1e9,
    )
    set_pct(row, peak)

    if spconv is not None:
        unit = 2 * x.stride * s
        shift = torch.div(x.coords[:, 1:].amin(0).to(torch.int64), unit, rounding_mode="floor")
        shift = shift * unit
        ref = _spconv_layer(k, s, cin, device)

        def sp_fwd():
            with torch.no_grad():
                # A new SparseConvTensor carries no indice cache: spconv builds its map here.
                return ref(_spconv_input(x, shift))

        t_sp = timeit(sp_fwd, device, reps)
        row["spconv_forward_ms"] = t_sp * 1e3
        row["ratio_forward_vs_spconv"] = t_fwd / t_sp
        if "gemm_only_ms" in row:
            # A floor: our map build plus the GEMMs alone, with no gather and no sum.
            row["ratio_map_plus_gemms_vs_spconv"] = (row["map_ms"] + row["gemm_only_ms"]) / (
                t_sp * 1e3
            )
        a, b = sp_fwd().features, sp_fwd().features
        # spconv's CPU scatter-add races between threads: two identical calls differ.
        row["spconv_run_to_run_max_abs_diff"] = float((a - b).abs().max())
        if device.type == "cpu":
            # On one thread spconv's CPU forward is deterministic (and correct): time it too.
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                row["spconv_forward_1thread_ms"] = timeit(sp_fwd, device, reps) * 1e3
            finally:
                torch.set_num_threads(threads)
            row["ratio_forward_vs_spconv_1thread"] = t_fwd * 1e3 / row["spconv_forward_1thread_ms"]
    return row, calls


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="batches 1 and 8, fewer repetitions")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batches", type=int, nargs="*", default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--memory-row", nargs=2, metavar=("LAYER", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_row:
        # A child of the run (common.memory_in_child): RSS tracks live memory from the start.
        exact_rss_mode()
        print(json.dumps(memory_row(args.memory_row[0], int(args.memory_row[1]))))
        return 0
    device = torch.device(args.device)
    # Both engines (and every model) are timed under the same allocator settings.
    tune_allocator()
    batches = args.batches or ([1, 8] if args.quick else [1, 8, 32])
    peaks = PeakReadings(device)
    rows, memory_checks = [], []
    for bs in batches:
        print(f"fp32 GEMM peak: {peaks.read():.1f} GFLOP/s on {device}")
        x, x_s2 = inputs(bs, device)
        reps = {1: 20, 8: 10}.get(bs, 9)
        if args.quick:
            reps = max(3, reps // 4)
        for name in LAYERS:
            row, calls = bench_layer(name, x, x_s2, device, reps, peaks.peak)
            # On CUDA the allocator's peak statistics are exact in-process (after all timings).
            memory_checks.append((row, calls if device.type == "cuda" else None))
            row["batch"] = bs
            rows.append(row)
            ratio = row.get("ratio_forward_vs_spconv")
            print(
                f"batch {bs:3d} {name:18s} voxels {row['voxels_in']:6d}->{row['voxels_out']:6d} "
                f"map {row['map_ms']:7.2f} ms  fwd {row['forward_ms']:7.2f} ms"
                + (f" (spconv {row['spconv_forward_ms']:7.2f} ms, x{ratio:.2f})" if ratio else "")
                + f"  fwd+bwd {row['forward_backward_ms']:7.2f} ms "
                f"= {row['forward_backward_pct_of_gemm_peak']:4.1f}% of peak "
                f"(best {row['forward_backward_pct_of_gemm_peak_best_rep']:4.1f}%)"
            )
    peaks.read()
    print(
        f"fp32 GEMM peak readings: {', '.join(f'{p:.1f}' for p in peaks.readings)} GFLOP/s; "
        f"percentages use the highest, {peaks.peak:.1f}"
    )
    for row in rows:
        set_pct(row, peaks.peak)
    for row, calls in memory_checks:
        if calls is not None:
            row.update(layer_memory(calls, device))
        else:
            row.update(memory_in_child(__file__, row["layer"], row["batch"]))
    k5 = [r for r in rows if r["layer"] == "k5_s1" and r["batch"] == max(batches)]
    summary = {
        **peaks.summary(),
        "max_ratio_forward_vs_spconv": max(
            (r["ratio_forward_vs_spconv"] for r in rows if "ratio_forward_vs_spconv" in r),
            default=None,
        ),
        "k5_fwd_bwd_pct_of_peak_at_largest_batch": k5[0]["forward_backward_pct_of_gemm_peak"]
        if k5
        else None,
        "k5_fwd_bwd_pct_of_peak_at_largest_batch_best_rep": k5[0][
            "forward_backward_pct_of_gemm_peak_best_rep"
        ]
        if k5
        else None,
    }
    payload = {"benchmark": "sparse_conv", "environment": environment(device), "summary": summary}
    payload["results"] = rows
    suffix = "" if device.type == "cpu" else f"_{device.type}"
    write_json(args.out or RESULTS / f"sparse_conv{suffix}.json", payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
