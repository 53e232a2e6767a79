"""`transloc3d info`: versions, devices and thread counts."""

from __future__ import annotations

import argparse
import json
from importlib import metadata

from transloc3d import __version__


def register(subparsers) -> None:
    """Add `info` to the `transloc3d` parser."""
    p = subparsers.add_parser("info", help="versions, devices and threads")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_info)


def environment_info() -> dict:
    """Versions, devices and thread counts that decide how fast and where transloc3d runs."""
    import platform

    import numpy
    import torch

    info = {
        "transloc3d": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cuda_available": torch.cuda.is_available(),
        "cuda_devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())],
        "mps_available": bool(
            getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()
        ),
        "default_device": "cuda" if torch.cuda.is_available() else "cpu",
        "mkldnn": torch.backends.mkldnn.is_available(),
    }
    try:
        import os

        info["cpu_count"] = os.cpu_count()
        info["cpu_affinity"] = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        pass
    try:
        info["spconv"] = metadata.version("spconv")
    except metadata.PackageNotFoundError:
        info["spconv"] = None
    return info


def _cmd_info(args: argparse.Namespace) -> int:
    info = environment_info()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        width = max(len(k) for k in info)
        for key, value in info.items():
            print(f"{key:<{width}}  {value}")
    return 0
