"""Process-level allocator settings (glibc ``malloc``) for speed and for memory measurement.

Nothing here runs on import: the ``transloc3d`` command and the benchmark scripts call these
functions explicitly, and library users may call them (or not) themselves.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

# mallopt parameter numbers of glibc's malloc.h.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.cache
def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return lib if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim") else None


def tune_allocator() -> bool:
    """Keep freed large blocks mapped instead of returning them to the system.

    PyTorch's CPU allocator hands every tensor to ``malloc``; glibc serves large ones with fresh
    page mappings and unmaps them on free, so every new activation tensor pays one page fault per
    4 KiB (what that cost: docs/models.md, Design notes). Raising glibc's mmap and trim
    thresholds (1 GiB / 2 GiB) makes freed memory reusable;
    the resident set then stays near its peak. Returns whether it took effect (glibc only).
    """
    libc = _libc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, 1 << 30)) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, 1 << 31)
    )


def exact_rss_mode() -> bool:
    """Make the resident set track live memory, for peak-memory measurements: every allocation
    above 64 KiB gets its own mapping, returned on free. It slows allocation down: use it only
    after all timings. Returns whether it took effect (glibc only)."""
    libc = _libc()
    return libc is not None and bool(libc.mallopt(_M_MMAP_THRESHOLD, 64 * 1024))


def release_free_memory() -> None:
    """Give free heap pages back to the system (``malloc_trim``), so that reusing them shows up
    as new resident memory."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
