"""Fixtures of the evaluation tests."""

from __future__ import annotations

import pytest

from tests.eval.helpers import COMMANDS


@pytest.fixture
def cli_main(monkeypatch):
    """The real `transloc3d` entry point with the data, eval and retrieval subcommands only, so
    that these tests do not depend on the other stages' imports."""
    from transloc3d import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", COMMANDS)
    return cli.main
