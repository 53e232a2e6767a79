"""A seeded fuzz of crafted index files (valid checksum, mutated header, faiss bytes,
positions and metadata): every one is refused naming the file or loads and searches; none
crashes the process (it runs in a process of its own: tests/retrieval/fuzz_index.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

FUZZ = Path(__file__).with_name("fuzz_index.py")


def test_crafted_index_files_are_refused_naming_the_file(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(FUZZ), str(tmp_path), "60"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-2000:]  # a crash or a refusal without the name
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert counts["tries"] == 180 and counts["refused"] > 100
    assert counts["refused"] + counts["loaded"] == counts["tries"]
