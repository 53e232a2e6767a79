"""A mini synthetic benchmark and tiny checkpoints, made once per test session."""

from __future__ import annotations

import pytest
import torch

#: A TransLoc3D with every block, small enough for CPU tests (the finest voxel 0.01 as trained).
TINY = {
    "name": "transloc3d",
    "channels": 8,
    "memory_sizes": [8],
    "attention_layers": 1,
    "feature_size": 16,
    "clusters": 4,
    "output_dim": 8,
}


@pytest.fixture(scope="session")
def mini_root(tmp_path_factory):
    """Root of a generated mini synthetic benchmark (dataset and test set "synthetic")."""
    from transloc3d.data.synth.generate import generate, preset_config

    root = tmp_path_factory.mktemp("viz_synth")
    generate(preset_config("mini"), root, workers=1)
    return root


def tiny_model(**overrides):
    from transloc3d.models import build_model

    torch.manual_seed(0)
    return build_model({**TINY, **overrides}).eval()


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    """name -> checkpoint path: "tiny" (TransLoc3D), "mink" (MinkLoc3D), "no_arf", "no_rw"."""
    from transloc3d.models import build_model
    from transloc3d.models.checkpoint import save_checkpoint

    folder = tmp_path_factory.mktemp("viz_ckpt")
    models = {
        "tiny": tiny_model(),
        "mink": build_model({"name": "minkloc3d", "planes": [8, 8, 8], "feature_size": 16}),
        "no_arf": tiny_model(arf=False),
        "no_rw": tiny_model(reweighting=False),
    }
    out = {}
    for name, model in models.items():
        out[name] = folder / f"{name}.pt"
        save_checkpoint(out[name], model)
    return out


@pytest.fixture
def viz_main(monkeypatch):
    """The real `transloc3d` entry point with only this stage's subcommands registered."""
    from transloc3d import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ("transloc3d.cli.show",))
    return cli.main
