"""Fixtures of the command-line tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def cli_main():
    """The real `transloc3d` entry point, every command group registered."""
    from transloc3d import cli

    return cli.main
