"""The targets of benchmarks/targets.yaml, for the scripts and the report."""

from __future__ import annotations

from pathlib import Path

import yaml

TARGETS_FILE = Path(__file__).resolve().parent / "targets.yaml"
TARGETS: dict = yaml.safe_load(TARGETS_FILE.read_text(encoding="utf-8"))


def verdict(ok: bool) -> str:
    """How the docs say whether a target holds, naming where it is written."""
    return f"{'met' if ok else 'not met'}, benchmarks/targets.yaml"
