"""Shared fixtures: real LiDAR submaps when the shared data folder is present."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REAL_SUBMAPS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_submaps"


@pytest.fixture(scope="session")
def real_clouds() -> list[torch.Tensor]:
    """The real submaps of ../shared/data/real_submaps: skipped where they are absent, except
    under CI (``TRANSLOC3D_CI=1``, set by .ci/run), whose machines have them: there a missing
    folder fails."""
    files = sorted(REAL_SUBMAPS.glob("*.bin"))
    if not files:
        message = f"no real submaps under {REAL_SUBMAPS}"
        if os.environ.get("TRANSLOC3D_CI") == "1":
            pytest.fail(f"{message}: CI has them, so this is a broken checkout")
        pytest.skip(message)
    return [torch.from_numpy(np.fromfile(f, dtype=np.float64).reshape(-1, 3)) for f in files]
