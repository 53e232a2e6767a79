"""The README's first command, timed in a fresh clone (issue 15): wall time and peak memory.

    python benchmarks/first_command.py [--workdir DIR] [--out FILE]

Clones this repository (its committed HEAD) into a new folder, runs the first line of the
README's first ``bash`` block there (the setup and ``transloc3d demo``) with ``bash -c``, and
records its wall time, the peak memory of its whole process tree (the demo, its
data-generation workers and data-loader worker: the sum of their proportional set sizes, which
counts a page that a forked worker shares with its parent once; sampled from ``/proc`` every
0.5 s, so Linux only), the largest single process's resident memory, and what the demo
wrote in ``out/demo/results.json`` (its table and the seconds of each stage). The fp32 GEMM
peak is read before and after, as the machine's speed to compare with. Results go to
``benchmarks/results/first_command.json``; the README's demo block is rendered from it by
``python benchmarks/report.py --readme README.md``.

The clone's virtual environment starts empty, so the setup really installs (from the package
index or the local wheel cache that pip is configured with); nothing of this checkout's
``.venv`` is used.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, gemm_peak_gflops, write_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def first_command(readme: Path) -> str:
    """The first line of the README's first ``bash`` block."""
    m = re.search(r"```bash\n(.*?)\n", readme.read_text())
    if m is None:
        raise ValueError(f"{readme}: no ```bash block")
    return m.group(1)


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        # The name in parentheses may hold spaces: the parent pid follows its closing one.
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        kids.setdefault(ppid, []).append(int(entry))
    return kids


def _memory_mib(pid: int) -> tuple[float, float]:
    """(RSS, PSS) of a process in MiB; PSS splits the pages it shares (a forked data-loader
    worker shares most of the trainer's) among their sharers, so PSS adds up over processes."""
    rss = pss = 0.0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Rss:"):
                rss = int(line.split()[1]) / 1024
            elif line.startswith("Pss:"):
                pss = int(line.split()[1]) / 1024
    except OSError:
        pass
    return rss, pss


def tree_memory_mib(root: int) -> tuple[float, float, float]:
    """(sum of PSS, sum of RSS, largest RSS) over ``root`` and all its descendants, MiB."""
    kids, todo, values = _children(), [root], []
    while todo:
        pid = todo.pop()
        values.append(_memory_mib(pid))
        todo += kids.get(pid, [])
    return sum(p for _, p in values), sum(r for r, _ in values), max(r for r, _ in values)


class MemorySampler(threading.Thread):
    """Peaks of :func:`tree_memory_mib` over the life of a process."""

    def __init__(self, pid: int, every: float = 0.5):
        super().__init__(daemon=True)
        self.pid, self.every = pid, every
        self.peak_pss = self.peak_sum = self.peak_one = 0.0
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(self.every):
            pss, total, one = tree_memory_mib(self.pid)
            self.peak_pss = max(self.peak_pss, pss)
            self.peak_sum, self.peak_one = max(self.peak_sum, total), max(self.peak_one, one)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, help="where to clone (default: a new temp folder)")
    ap.add_argument("--out", type=Path, default=RESULTS / "first_command.json")
    args = ap.parse_args(argv)
    command = first_command(REPO / "README.md")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="transloc3d-first-"))
    clone = work / "transloc3d"
    if clone.exists():
        ap.error(f"{clone} exists: give a new --workdir")
    commit = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(clone)], check=True)
    # Nothing of this checkout's activated virtual environment may leak into the clone's setup.
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join(
        p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(str(REPO))
    )
    peak_before = gemm_peak_gflops(torch.device("cpu"))
    log = work / "first_command.log"
    print(f"running in {clone}: {command}\n  (output in {log})", flush=True)
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            ["bash", "-c", command], cwd=clone, env=env, stdout=fh, stderr=subprocess.STDOUT
        )
        sampler = MemorySampler(proc.pid)
        sampler.start()
        rc = proc.wait()
        sampler.done.set()
        sampler.join()
    wall = time.perf_counter() - t0
    peak_after = gemm_peak_gflops(torch.device("cpu"))
    results = clone / "out" / "demo" / "results.json"
    demo = json.loads(results.read_text()) if results.is_file() else None
    tail = log.read_text().splitlines()[-25:]
    payload = {
        "benchmark": "first_command",
        "command": command,
        "commit": commit,
        "clone": str(clone),
        "returncode": rc,
        "wall_s": wall,
        "peak_pss_tree_mib": sampler.peak_pss,
        "peak_rss_tree_mib": sampler.peak_sum,
        "peak_rss_process_mib": sampler.peak_one,
        "demo": demo,
        "setup_s": None if demo is None else wall - demo["seconds"]["total"],
        "log_tail": tail,
        "environment": environment(torch.device("cpu")) | {"cpus": os.cpu_count()},
        "summary": {
            "gemm_peak_gflops": max(peak_before, peak_after),
            "gemm_peak_readings": [peak_before, peak_after],
        },
    }
    write_json(args.out, payload)
    print(
        f"rc {rc}, {wall / 60:.1f} min, peak memory {sampler.peak_pss / 1024:.2f} GiB "
        f"(largest process {sampler.peak_one / 1024:.2f} GiB)"
    )
    return rc


if __name__ == "__main__":
    sys.exit(main())
