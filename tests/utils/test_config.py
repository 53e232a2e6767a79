"""Configs found by name or path, and overrides that name the key they break."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from transloc3d.utils.config import (
    ConfigError,
    apply_overrides,
    config_file,
    from_mapping,
    packaged_configs,
)


def test_a_shipped_config_is_found_by_name_and_a_path_by_path(tmp_path, monkeypatch):
    shipped = packaged_configs("train")
    assert {"synthetic_tiny", "oxford_baseline", "refine"} <= set(shipped)
    monkeypatch.chdir(tmp_path)  # from any folder
    assert config_file("synthetic_tiny", "train", "training config") == shipped["synthetic_tiny"]
    own = tmp_path / "mine.yaml"
    own.write_text("seed: 1\n")
    assert config_file(own, "train", "training config") == own
    assert config_file("mine.yaml", "train", "training config").resolve() == own
    with pytest.raises(ConfigError, match=r"synthetic_tny: no training config file .* refine"):
        config_file("synthetic_tny", "train", "training config")


@dataclass(frozen=True)
class Inner:
    lr: float = 1e-3
    milestones: tuple[int, ...] = (20,)


@dataclass(frozen=True)
class Outer:
    name: str = "a"
    inner: Inner = field(default_factory=Inner)


def test_overrides_are_typed_and_name_the_key():
    cfg = from_mapping(Outer, apply_overrides({}, ["inner.lr=1e-4", "inner.milestones=[5,8]"]), "t")
    assert cfg == Outer(inner=Inner(lr=1e-4, milestones=(5, 8)))
    with pytest.raises(ConfigError, match="inner.lrr"):
        from_mapping(Outer, apply_overrides({}, ["inner.lrr=1"]), "test")
    with pytest.raises(ConfigError, match="inner.lr"):
        from_mapping(Outer, {"inner": {"lr": "fast"}}, "test")
