"""Where the time of one `transloc3d index query` goes: the whole command, and its start-up in
stages (imports, checkpoint and network, index, the query), with and without compiled bytecode.

python benchmarks/query_startup.py --index INDEX --checkpoint CKPT --cloud CLOUD [--reps 3]

Each measurement runs in a fresh process (as a user's command does). "Without bytecode" points
PYTHONPYCACHEPREFIX at an empty folder, so that every module is compiled from source, as on the
first start after `pip install --no-compile`, or on every start where the environment cannot be
written to or PYTHONDONTWRITEBYTECODE is set. Writes benchmarks/results/query_startup.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, gemm_peak_gflops, write_json  # noqa: E402

# Runs in the child: the stages of `index query`, timed one after the other.
STAGES = """
import json, sys, time
from pathlib import Path
t0 = time.perf_counter()
import torch
t1 = time.perf_counter()
from transloc3d.cli import build_parser
from transloc3d.data.lidar.formats import read_cloud
from transloc3d.retrieval.index import PlaceIndex
from transloc3d.retrieval.recognizer import PlaceRecognizer
t2 = time.perf_counter()
index = PlaceIndex.load(sys.argv[1])
t3 = time.perf_counter()
rec = PlaceRecognizer.from_checkpoint(sys.argv[2], index)
t4 = time.perf_counter()
points, prepared = read_cloud(Path(sys.argv[3]))
rec.query(points, 5, prepared=prepared)
t5 = time.perf_counter()
rec.query(points, 5, prepared=prepared)
t6 = time.perf_counter()
print(json.dumps({"import_torch": t1 - t0, "import_transloc3d": t2 - t1, "load_index": t3 - t2,
                  "checkpoint_and_network": t4 - t3, "first_query": t5 - t4,
                  "next_query": t6 - t5}))
"""


def _run(cmd: list[str], env: dict) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return time.perf_counter() - t, out


def _measure(args, compiled: bool) -> dict:
    walls, stages = [], []
    for _ in range(args.reps):
        env = dict(os.environ)
        with tempfile.TemporaryDirectory() as empty:
            if not compiled:
                env["PYTHONPYCACHEPREFIX"] = empty
            query = [sys.executable, "-m", "transloc3d", "index", "query", "--index"]
            query += [str(args.index), "--checkpoint", str(args.checkpoint), str(args.cloud)]
            walls.append(_run(query, env)[0])
        with tempfile.TemporaryDirectory() as empty:
            if not compiled:
                env["PYTHONPYCACHEPREFIX"] = empty
            cmd = [sys.executable, "-c", STAGES, str(args.index), str(args.checkpoint)]
            stages.append(json.loads(_run([*cmd, str(args.cloud)], env)[1].splitlines()[-1]))
    return {
        "command_s": statistics.median(walls),
        "command_s_all": walls,
        "stages_s": {k: statistics.median(s[k] for s in stages) for k in stages[0]},
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=Path, required=True)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--cloud", type=Path, required=True)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "query_startup.json")
    args = parser.parse_args(argv)
    import torch

    payload = {
        "benchmark": "query_startup",
        "environment": environment(torch.device("cpu")),
        "gemm_peak_gflops": gemm_peak_gflops(torch.device("cpu")),
        "cores": os.cpu_count(),
        "compiled": _measure(args, compiled=True),
        "no_bytecode": _measure(args, compiled=False),
    }
    for k in ("compiled", "no_bytecode"):
        print(k, json.dumps(payload[k]))
    write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
