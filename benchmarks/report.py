"""Render the benchmark JSON files under benchmarks/results/ as the README's markdown tables.

python benchmarks/report.py [FILE.json ...]      # print the tables
python benchmarks/report.py --readme README.md   # rewrite the README's table blocks
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _one_thread(r: dict) -> str:
    t = r.get("spconv_forward_1thread_ms")
    return "—" if t is None else f"{t:.2f} ({r['ratio_forward_vs_spconv_1thread']:.2f})"


def sparse_conv_table(payload: dict) -> str:
    lines = [
        _header(payload),
        "",
        "| batch | layer | voxels in→out | pairs/out | map ms | fwd ms (map incl.) | spconv fwd ms "
        "| ours/spconv | GEMMs alone ms (map + GEMMs)/spconv | spconv 1-thread ms (ours/it) "
        "| fwd+bwd ms | fwd+bwd % of GEMM peak (best repeat) | peak MiB fwd / fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in payload["results"]:
        sp = r.get("spconv_forward_ms")
        ratio = r.get("ratio_forward_vs_spconv")
        mem = [r.get("peak_mem_forward_mib"), r.get("peak_mem_forward_backward_mib")]
        mem_s = " / ".join("—" if m is None else f"{m:.0f}" for m in mem)
        lines.append(
            f"| {r['batch']} | {r['layer']} | {r['voxels_in']}→{r['voxels_out']} "
            f"| {r['pairs_per_output']:.1f} | {r['map_ms']:.2f} | {r['forward_ms']:.2f} "
            f"| {'—' if sp is None else f'{sp:.2f}'} | {'—' if ratio is None else f'{ratio:.2f}'} "
            f"| {_floor(r)} | {_one_thread(r)} "
            f"| {r['forward_backward_ms']:.2f} | {r['forward_backward_pct_of_gemm_peak']:.1f}"
            f"{_best_fb(r)} | {mem_s} |"
        )
    return "\n".join(lines)


def _floor(r: dict) -> str:
    t, ratio = r.get("gemm_only_ms"), r.get("ratio_map_plus_gemms_vs_spconv")
    if t is None:
        return "—"
    return f"{t:.2f}" + ("" if ratio is None else f" ({ratio:.2f})")


def _best_fb(r: dict) -> str:
    best = r.get("forward_backward_pct_of_gemm_peak_best_rep")  # absent from older results
    return "" if best is None else f" ({best:.1f})"


def _header(payload: dict) -> str:
    env, summary = payload["environment"], payload["summary"]
    readings = summary.get("gemm_peak_readings")
    when = (
        "measured in the same run"
        if readings is None  # results of older runs: one reading, before the timings
        else f"the highest of {len(readings)} readings during the run, "
        f"{min(readings):.0f}-{max(readings):.0f}"
    )
    return (
        f"`{env['command']}` — torch {env['torch']}, {env['threads']} threads, {env['device']}, "
        f"fp32 GEMM peak {summary['gemm_peak_gflops']:.0f} GFLOP/s ({when})"
    )


def _best(r: dict) -> str:
    best = r.get("pct_of_gemm_peak_best_rep")  # absent from results of older runs
    return "" if best is None else f"{best:.1f} ({r['reps']} repeats)"


def _mib(r: dict) -> str:
    mem = r.get("peak_mem_mib")
    return "—" if mem is None else f"{mem:.0f} MiB"


def model_table(payload: dict) -> str:
    lines = [
        _header(payload),
        "",
        "| model | parameters | batch | clouds/s | GFLOP/cloud | GFLOP/s | % of GEMM peak "
        "| best repeat: % of peak | peak memory added |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in payload["results"]:
        if r["kind"] != "inference":
            continue
        lines.append(
            f"| {r['model']} | {r['parameters'] / 1e6:.2f} M | {r['batch']} "
            f"| {r['clouds_per_s']:.1f} | {r['gflop_per_cloud']:.2f} | {r['gflop_per_s']:.0f} "
            f"| {r['pct_of_gemm_peak']:.1f} | {_best(r)} | {_mib(r)} |"
        )
    lines += [
        "",
        "| model | training step (forward, loss, backward, Adam) | batch | s/step "
        "| clouds/s | peak memory added |",
        "|---|---|---|---|---|---|",
    ]
    for r in payload["results"]:
        if r["kind"] == "train":
            lines.append(
                f"| {r['model']} | | {r['batch']} | {r['step_s']:.2f} | {r['clouds_per_s']:.1f} "
                f"| {_mib(r)} |"
            )
    return "\n".join(lines)


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def train_table(payload: dict) -> str:
    """benchmarks/train.py: per training step, speed, the time outside the network, FLOP/s."""
    lines = [_header(payload)]
    if payload.get("quick"):
        lines[0] += " — `--quick`: a check that the script runs, not the benchmark's rows"
    ds = payload.get("dataset", {})
    lines[0] += (
        f"; {ds.get('training_submaps')} training submaps of `{ds.get('root')}` "
        f"(setting {ds.get('setting')})"
    )
    lines += [
        "",
        "| model | batch | backprop | batches | clouds/s | s/step (best) | outside network % "
        "(wait · masks · collate · loss) | optimizer % | GFLOP/cloud fwd | GFLOP/step "
        "| GFLOP/s | % of GEMM peak (best step) | peak memory added |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in payload["results"]:
        sh = r["shares"]
        parts = " · ".join(_pct(sh[p]) for p in ("wait", "masks", "collate", "loss"))
        backprop = f"multi-staged ({r['chunk_size']})" if r["multistage"] else "one pass"
        batches = r["batches_source"]
        if batches != "sampler":
            batches += f" ({r['distinct_submaps_per_batch']:.0f} distinct)"
        lines.append(
            f"| {r['model']} | {r['batch']} | {backprop} | {batches} | {r['clouds_per_s']:.1f} "
            f"| {r['step_s']:.2f} ({r['step_s_best']:.2f}) "
            f"| {_pct(r['outside_network_share'])} ({parts}) | {_pct(sh['optimizer'])} "
            f"| {r['gflop_per_cloud_forward']:.2f} | {r['gflop_per_step']:.0f} "
            f"| {r['gflop_per_s']:.0f} | {r['pct_of_gemm_peak']:.1f} "
            f"({r['pct_of_gemm_peak_best_step']:.1f}) | {_mib(r)} |"
        )
    s = payload["summary"]
    targets = []
    for model in ("transloc3d", "minkloc3d"):
        share = s.get(f"{model}_batch32_outside_network_share")
        if share is not None:
            met = "met" if s[f"{model}_batch32_outside_share_met"] else "not met"
            targets.append(
                f"{model} outside the network at batch 32: {_pct(share)} % "
                f"(target at most {100 * s['target_outside_network_share_max']:.0f} %: {met})"
            )
    pct = s.get("transloc3d_batch32_pct_of_peak")
    if pct is not None:
        met = "met" if s["transloc3d_batch32_pct_met"] else "not met"
        targets.append(
            f"transloc3d training step at batch 32: {pct:.1f} % of the GEMM peak "
            f"(target at least {s['target_transloc3d_pct_of_peak_min']:.0f} %: {met})"
        )
    if targets:
        lines += ["", "; ".join(targets) + "."]
    return "\n".join(lines)


RENDERERS = {"sparse_conv": sparse_conv_table, "model": model_table, "train": train_table}


def update_readme(readme: Path) -> None:
    """Replace every ``<!-- BEGIN name ... -->`` ... ``<!-- END name -->`` block of the README
    with the table rendered from ``benchmarks/results/name.json``."""
    from transloc3d.utils.io import atomic_write_text

    text = readme.read_text()
    pattern = re.compile(r"(<!-- BEGIN (\w+)[^>]*-->\n)(.*?)(\n<!-- END \2 -->)", re.S)

    def render(m: re.Match) -> str:
        payload = json.loads((RESULTS / f"{m.group(2)}.json").read_text())
        return m.group(1) + RENDERERS[payload["benchmark"]](payload) + m.group(4)

    atomic_write_text(readme, pattern.sub(render, text))
    print(f"updated {readme}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="JSON results (default: all)")
    parser.add_argument("--readme", type=Path, help="rewrite this README's table blocks")
    args = parser.parse_args(argv)
    if args.readme is not None:
        update_readme(args.readme)
        return 0
    for f in args.files or sorted(RESULTS.glob("*.json")):
        if not f.is_file():
            parser.error(f"no such results file: {f}")
        payload = json.loads(f.read_text())
        render = RENDERERS.get(payload.get("benchmark"))
        if render is None:
            continue
        print(f"### {f.name}\n")
        print(render(payload))
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
