"""Subcommands of this stage (see transloc3d.cli)."""


def register(subparsers) -> None:
    """Add this stage's subcommands to the `transloc3d` parser."""
