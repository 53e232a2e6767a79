"""The `transloc3d` command line: a thin dispatcher over the stage packages.

Each stage package owns its subcommands in a ``commands`` module exposing ``register(subparsers)``;
this file only assembles them, so that a reader finds a command next to the code it drives.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from importlib import metadata

from transloc3d import __version__

# Stage modules that contribute subcommands. Each must define ``register(subparsers)`` and keep
# its top-level imports light (heavy imports go inside the handlers) so that `--help` stays fast.
COMMAND_MODULES = (
    "transloc3d.data.commands",
    "transloc3d.models.commands",
    "transloc3d.train.commands",
    "transloc3d.eval.commands",
    "transloc3d.retrieval.commands",
    "transloc3d.viz.commands",
    "transloc3d.demo.commands",
)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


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


def build_parser() -> argparse.ArgumentParser:
    """The `transloc3d` argument parser with every stage's subcommands."""
    parser = argparse.ArgumentParser(
        prog="transloc3d",
        description="LiDAR point-cloud place recognition with TransLoc3D (pure PyTorch).",
    )
    parser.add_argument("--version", action="version", version=f"transloc3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    info = sub.add_parser("info", help="versions, devices and threads")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_cmd_info)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the `transloc3d` command line; returns the exit status (2 on a user error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from transloc3d.utils.runtime import tune_allocator

    tune_allocator()
    try:
        return int(args.func(args) or 0)
    except (CLIError, FileNotFoundError, ValueError) as exc:
        print(f"transloc3d {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
