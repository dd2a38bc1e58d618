"""Dotted `key=value` config overrides (`--set loop_closure.descriptor=scan-context`) and sweeps over them."""
from __future__ import annotations

import itertools
from pathlib import Path

import yaml

from slam.config import SlamConfig, load_config
from slam.errors import ConfigError


def parse_set(text: str) -> tuple[str, list]:
    """'a.b=1,2' -> ('a.b', [1, 2]); values are YAML scalars (2 -> int, true -> bool, null -> None).
    A value holding commas inside brackets stays one value ('x=[1,2]' -> [[1, 2]])."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or "." not in key:
        raise ConfigError(f"--set {text!r}: expected section.key=value (e.g. loop_closure.descriptor=scan-context)")
    parts = [raw] if raw.strip().startswith(("[", "(", "{")) else raw.split(",")
    try:
        values = [yaml.safe_load(p.strip()) if p.strip() else None for p in parts]
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {text!r}: {e}") from None
    return key, values


def sweep(sets: list[str]) -> list[dict[str, object]]:
    """Cartesian product of every --set: ['a.x=1,2', 'b.y=3'] -> [{a.x: 1, b.y: 3}, {a.x: 2, b.y: 3}].
    No --set gives one empty override (the config as it is)."""
    parsed = [parse_set(s) for s in sets]
    keys = [k for k, _ in parsed]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"--set names a key twice: {keys}")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in parsed))]


def apply_overrides(config: SlamConfig, overrides: dict[str, object]) -> SlamConfig:
    """A copy of `config` with dotted keys set, validated like a config file (unknown keys are errors)."""
    data = config.model_dump(mode="json")
    for dotted, value in overrides.items():
        node = data
        *path, leaf = dotted.split(".")
        for part in path:
            if not isinstance(node.get(part), dict):
                raise ConfigError(f"--set {dotted}: no config section {part!r}")
            node = node[part]
        if leaf not in node:
            raise ConfigError(f"--set {dotted}: unknown key {leaf!r} (see `pse-slam dump-config`)")
        node[leaf] = value
    return load_config(None, **data)


def load_with_overrides(path: Path | None, overrides: dict[str, object]) -> SlamConfig:
    """The config file (or the defaults) with `overrides` applied."""
    return apply_overrides(load_config(path), overrides)
