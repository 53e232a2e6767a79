"""Nested dataclass configs from YAML mappings, with errors that name the key and the file.

A config is a dataclass whose fields are ints, floats, bools, strings, tuples of those, nested
config dataclasses, or ``dict`` (a free mapping, e.g. an inline model config that its own
loader checks). ``from_mapping`` refuses unknown keys and ill-typed values; ``apply_overrides``
takes ``dotted.key=value`` strings (values parsed as YAML: ``optim.lr=1e-4``,
``schedule.milestones=[80,120]``).
"""

from __future__ import annotations

import dataclasses
import os
import re
import typing
from pathlib import Path
from typing import Any

import yaml

from transloc3d.errors import InputError


class ConfigError(InputError):
    """An invalid config: the message names the key and where it came from."""


#: The configs that ship with the package: ``configs/train/*.yaml`` and ``configs/models``.
PACKAGED_CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def packaged_configs(kind: str) -> dict[str, Path]:
    """Name -> file of the configs of ``kind`` ("train" or "models") that ship with transloc3d."""
    return {p.stem: p for p in sorted((PACKAGED_CONFIGS / kind).glob("*.yaml"))}


def config_file(value: str | os.PathLike, kind: str, what: str) -> Path:
    """The YAML file ``value`` names: a path to a file, or the name of a config that ships
    with the package (``synthetic_tiny``, ``oxford_baseline``, ...). Refused naming both the
    path and the shipped names when it is neither."""
    path = Path(value)
    if path.is_file():
        return path
    shipped = packaged_configs(kind)
    if str(value) in shipped:
        return shipped[str(value)]
    raise ConfigError(
        f"{value}: no {what} file of that name, nor a {what} that ships with transloc3d "
        f"({', '.join(shipped)})"
    )


def _type_name(hint) -> str:
    return getattr(hint, "__name__", str(hint))


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against ``hint``; ``where`` is "SOURCE: key a.b" for messages."""
    origin = typing.get_origin(hint)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        errors = []
        for option in typing.get_args(hint):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(hint):
        source, _, key = where.rpartition(": key ")
        return from_mapping(hint, value, source, prefix=key + ".")
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a mapping, got {value!r}")
        return dict(value)
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        # YAML 1.1 reads 1e-4 (no dot) as a string: take it as the number it spells.
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            value = float(value)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is Any:
        ok = True
    else:
        ok = isinstance(value, hint)
    if not ok:
        raise ConfigError(f"{where} must be of type {_type_name(hint)}, got {value!r}")
    return value


def from_mapping(cls, data: Any, where: str, prefix: str = ""):
    """An instance of dataclass ``cls`` from a mapping; missing keys take their defaults.

    ``where`` names the source (a file) and ``prefix`` the section (``"optim."``) in messages.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        section = f"section {prefix[:-1]!r}" if prefix else "the config"
        raise ConfigError(f"{where}: {section} must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(
                f"{where}: unknown key {prefix + str(key)!r} (known keys"
                f"{' of ' + prefix[:-1] if prefix else ''}: {', '.join(known)})"
            )
        kwargs[key] = _coerce(value, hints[key], f"{where}: key {prefix}{key}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def to_mapping(obj) -> Any:
    """Plain (YAML/JSON-ready) data of a config dataclass; tuples become lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def apply_overrides(data: dict, overrides: list[str], where: str = "override") -> dict:
    """A copy of the mapping ``data`` with ``a.b.c=value`` overrides set (values as YAML)."""
    import copy

    data = copy.deepcopy(data)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{where} {item!r}: expected dotted.key=value")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{where} {item!r}: value is not valid YAML ({exc})") from None
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"{where} {item!r}: {part!r} is not a section")
            node = child
        node[parts[-1]] = value
    return data
