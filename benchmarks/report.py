"""Render the benchmark JSON files under benchmarks/results/ as the README's markdown tables.

python benchmarks/report.py [sparse_conv.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def sparse_conv_table(payload: dict) -> str:
    env, summary = payload["environment"], payload["summary"]
    lines = [
        f"`{env['command']}` — torch {env['torch']}, {env['threads']} threads, {env['device']}, "
        f"fp32 GEMM peak {summary['gemm_peak_gflops']:.0f} GFLOP/s (measured in the same run)",
        "",
        "| batch | layer | voxels in→out | pairs/out | map ms | fwd ms (map incl.) | spconv fwd ms "
        "| ours/spconv | fwd+bwd ms | fwd+bwd % of GEMM peak | peak MiB fwd / fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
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
            f"| {r['forward_backward_ms']:.2f} | {r['forward_backward_pct_of_gemm_peak']:.1f} "
            f"| {mem_s} |"
        )
    return "\n".join(lines)


RENDERERS = {"sparse_conv": sparse_conv_table}


def main(argv: list[str]) -> int:
    files = [Path(a) for a in argv] or sorted(RESULTS.glob("*.json"))
    for f in files:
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
