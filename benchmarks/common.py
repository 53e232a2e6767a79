"""Shared pieces of the benchmark scripts: real submaps, timing, peak memory, GEMM peak, JSON."""

from __future__ import annotations

import json
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from transloc3d.utils.runtime import release_free_memory

REAL_SUBMAPS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_submaps"
RESULTS = Path(__file__).resolve().parent / "results"


def load_real_submaps(folder: Path = REAL_SUBMAPS) -> list[torch.Tensor]:
    """The benchmark's real LiDAR submaps: float64 4096 x 3 .bin files."""
    files = sorted(Path(folder).glob("*.bin"))
    if not files:
        raise FileNotFoundError(f"no .bin submaps under {folder}")
    return [torch.from_numpy(np.fromfile(f, dtype=np.float64).reshape(-1, 3)) for f in files]


def batch_of(clouds: list[torch.Tensor], n: int) -> list[torch.Tensor]:
    """``n`` clouds, cycling through the real ones."""
    return [clouds[i % len(clouds)].float() for i in range(n)]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_reps(
    fn: Callable[[], object], device: torch.device, reps: int, warmup: int = 1
) -> list[float]:
    """Wall times of ``reps`` calls of ``fn`` after ``warmup`` calls, in seconds."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return times


def timeit(fn: Callable[[], object], device: torch.device, reps: int, warmup: int = 1) -> float:
    """Median wall time of ``fn`` in seconds."""
    return statistics.median(time_reps(fn, device, reps, warmup))


def _proc_status_kib(field: str) -> int | None:
    """A memory figure of /proc/self/status (``VmHWM``, ``VmRSS``), in KiB; None off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_memory_mib(fn: Callable[[], object], device: torch.device) -> float | None:
    """Peak memory that one call of ``fn`` adds: the CUDA allocator's peak on GPU; on Linux CPUs
    the resident-set high-water mark (reset through /proc/self/clear_refs) above the RSS before,
    which is the peak of live memory after :func:`exact_rss_mode`."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - before) / 2**20
    release_free_memory()
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return None
    before = _proc_status_kib("VmRSS")
    fn()
    peak = _proc_status_kib("VmHWM")
    if before is None or peak is None:
        return None
    return max(peak - before, 0) / 1024


def memory_in_child(script: str, *args: object) -> dict:
    """Run ``python script --memory-row *args`` and return the JSON object its last line
    prints. Peak memory on CPUs is measured in a fresh process: after the timings the heap of
    the timed process has grown (freed blocks stay mapped), and its resident-set figures then
    overstated peaks several-fold (TransLoc3D inference at batch 16: +534 MiB in-process,
    80-113 MiB fresh)."""
    cmd = [sys.executable, script, "--memory-row", *map(str, args)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def fresh_process_memory(script: str, device: torch.device, in_process, *args) -> dict:
    """A row's peak memory, measured where it is exact: on CUDA in this process
    (``in_process(*args)``, the allocator's own statistics), on CPUs in a fresh process
    (:func:`memory_in_child` of ``script``, whose ``--memory-row ARGS`` calls ``in_process``)."""
    if device.type == "cuda":
        return in_process(*args)
    return memory_in_child(script, *args)


def warm_peak_mib(fn: Callable[[], object], device: torch.device, warmup: int) -> float | None:
    """:func:`peak_memory_mib` of one call of ``fn`` after ``warmup`` calls (which fault in the
    pages a long run pays for once)."""
    for _ in range(warmup):
        fn()
    return peak_memory_mib(fn, device)


def set_pct_of_peak(row: dict, peak: float, rates: dict[str, str]) -> None:
    """``row[pct] = 100 * row[rate] / peak`` for each ``rate -> pct`` of ``rates``: a row's
    GFLOP/s as shares of the run's GEMM peak."""
    for rate, pct in rates.items():
        row[pct] = 100 * row[rate] / peak


def gemm_peak_gflops(device: torch.device, n: int = 4096, reps: int = 5) -> float:
    """fp32 GEMM throughput of this machine, in GFLOP/s: the best of ``reps`` n^3 matmuls."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    c = torch.empty(n, n, device=device)
    torch.mm(a, b, out=c)
    sync(device)
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        torch.mm(a, b, out=c)
        sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


class PeakReadings:
    """The fp32 GEMM peak, read several times during a run (before each block of timings and
    after the last one); the run's peak is the highest reading. On a shared machine one
    reading taken during a neighbour's burst would otherwise flatter every percentage."""

    def __init__(self, device: torch.device, reps: int = 5):
        self.device, self.reps, self.readings = device, reps, []

    def read(self) -> float:
        self.readings.append(gemm_peak_gflops(self.device, reps=self.reps))
        return self.readings[-1]

    @property
    def peak(self) -> float:
        return max(self.readings)

    def summary(self) -> dict:
        return {"gemm_peak_gflops": self.peak, "gemm_peak_readings": list(self.readings)}


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def portable_command(argv: list[str]) -> str:
    """The command line as a reader of the docs can run it from a clone: ``python`` and the
    script, with absolute paths under the current folder written relative to it."""
    cwd = Path.cwd().resolve()
    out = []
    for arg in argv:
        p = Path(arg)
        if p.is_absolute() and p.resolve().is_relative_to(cwd):
            arg = str(p.resolve().relative_to(cwd))
        out.append(arg)
    return " ".join(["python", *out])


def environment(device: torch.device) -> dict:
    return {
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or platform.machine(),
        "platform": platform.platform(),
        "command": portable_command(sys.argv),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def write_json(path: Path, payload: dict) -> None:
    from transloc3d.utils.io import atomic_write_text

    atomic_write_text(path, json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")
