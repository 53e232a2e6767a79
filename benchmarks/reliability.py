"""What holds when things go wrong: the fault-injection tests by class, a larger fuzz of
crafted index files, and the peak memory of `embed` on clouds far larger than a submap.

python benchmarks/reliability.py [--fuzz 400] [--out benchmarks/results/reliability.json]

- Classes of the fault-injection suite (each test a try; it holds when the test passes):
  faults (SIGKILL at random moments, a full disk, changed bytes in checkpoints, interrupted
  writes), bad inputs (lying PCD/PLY headers, implausible poses and times, out-of-range
  configs, sparse scans), hostile inputs (paths out of a dataset, crafted index files),
  concurrency (two writers on a run folder, a lock left by a dead process).
- The fuzz: ``--fuzz`` crafted files per index kind (tests/retrieval/fuzz_index.py, in its own
  process): refused naming the file, or loaded and searched; none may crash.
- `embed` of one cloud of 4096 to 2x10^6 points, each in a fresh process: the peak resident
  memory it added and whether it was refused (above ``max_points_per_cloud``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, write_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: Class -> the tests (file, or file::name prefix) that try it.
CLASSES = {
    "faults": [
        "tests/train/test_faults.py::test_ten_kills",
        "tests/train/test_faults.py::test_a_full_disk",
        "tests/train/test_faults.py::test_a_changed_value",
        "tests/train/test_faults.py::test_temporaries",
        "tests/train/test_faults.py::test_resuming",
        "tests/train/test_trainer.py::test_sigkill",
        "tests/utils/test_io.py",
    ],
    "bad inputs": [
        "tests/data/lidar/test_plausibility.py",
        "tests/data/lidar/test_formats.py::test_a_p",
        "tests/train/test_faults.py::test_out_of_range",
        "tests/train/test_faults.py::test_an_edited_config",
        "tests/retrieval/test_recognizer.py::test_bad_clouds",
        "tests/retrieval/test_recognizer.py::test_a_nearly_empty",
    ],
    "hostile inputs": [
        "tests/data/benchmark/test_containment.py",
        "tests/retrieval/test_index_fuzz.py",
    ],
    "concurrency": [
        "tests/train/test_faults.py::test_a_second_writer",
        "tests/train/test_faults.py::test_two_trainings",
    ],
}
SIZES = (4096, 65536, 100_000, 1_000_000, 2_000_000)

EMBED = """
import json, sys, resource, torch
from transloc3d.models import build_model
name, n = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)
model = build_model(name)
cloud = torch.rand(n, 3) * 2 - 1
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    model.embed([cloud])
    refused = None
except ValueError as exc:
    refused = str(exc)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"peak_added_mib": (after - before) / 1024, "refused": refused}))
"""


def run_class(name: str, selectors: list[str]) -> dict:
    """pytest on the class's tests; tries, held and the names of those that did not hold."""
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "report.xml"
        files = sorted({s.split("::")[0] for s in selectors})
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *files]
        cmd += [f"--junitxml={xml}"]
        subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        cases = ET.parse(xml).getroot().iter("testcase")
    tried, failed = 0, []
    for case in cases:
        file = case.get("classname", "").replace(".", "/") + ".py"
        test = case.get("name", "")
        chosen = [s for s in selectors if s.split("::")[0] == file]
        if not any("::" not in s or test.startswith(s.split("::")[1]) for s in chosen):
            continue
        if case.find("skipped") is not None:
            continue
        tried += 1
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(test)
    return {"class": name, "tries": tried, "held": tried - len(failed), "not_held": failed}


def fuzz(tries: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, str(REPO / "tests/retrieval/fuzz_index.py"), tmp, str(tries)],
            capture_output=True,
            text=True,
        )
    counts = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else {}
    return {"per_kind": tries, "returncode": proc.returncode, **counts}


def embed_memory() -> list[dict]:
    rows = []
    for model in ("transloc3d", "minkloc3d"):
        for n in SIZES:
            proc = subprocess.run(
                [sys.executable, "-c", EMBED, model, str(n)], capture_output=True, text=True
            )
            row = {"model": model, "points": n, "returncode": proc.returncode}
            if proc.returncode == 0:
                row |= json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"  embed {model} {n} points: {row}")
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz", type=int, default=400, help="crafted index files per kind")
    ap.add_argument("--out", type=Path, default=RESULTS / "reliability.json")
    args = ap.parse_args(argv)
    import torch

    classes = []
    for name, selectors in CLASSES.items():
        classes.append(run_class(name, selectors))
        print(classes[-1])
    payload = {
        "benchmark": "reliability",
        "environment": environment(torch.device("cpu")),
        "classes": classes,
        "fuzz": fuzz(args.fuzz),
        "embed": embed_memory(),
    }
    print(payload["fuzz"])
    write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
