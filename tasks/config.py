"""Task configuration: YAML files in configs/tasks/, inheritance, and checked overrides.

A task config is a nested dict loaded from `configs/tasks/<file>.yaml`. A file may start with
`inherit: other.yaml` (same folder): the other file is loaded first and this one is merged over it
(dicts merge key by key, everything else replaces). Overrides given to `tasks.make` follow the same
rule, may use dotted keys ("scene.gap") and must name keys that exist: an unknown key raises an
error that lists the valid ones at that level.
"""
from __future__ import annotations

import copy
import os
from typing import Any, Mapping

import yaml

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "tasks")


def load_yaml_config(filename: str, folder: str = CONFIG_DIR) -> dict:
    """Load `folder/filename`, resolving `inherit:` chains."""
    path = filename if os.path.isabs(filename) else os.path.join(folder, filename)
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a task config must be a mapping, got {type(data).__name__}")
    parent = data.pop("inherit", None)
    if parent is None:
        return data
    base = load_yaml_config(parent, os.path.dirname(path))
    return merge(base, data, strict=False, where=path)


def merge(base: Mapping, changes: Mapping, strict: bool = True, where: str = "config") -> dict:
    """`base` with `changes` merged over it (a new dict). strict: every key must exist in base.

    A base value of None accepts any mapping (an optional section such as `start_pose`).
    """
    out = copy.deepcopy(dict(base))
    for key, value in expand_dotted(changes).items():
        if strict and key not in out:
            raise KeyError(f"unknown key {key!r} in {where}; valid keys: {sorted(out)}")
        if strict and not _same_kind(out[key], value):
            raise ValueError(f"{where}.{key} must be {_kind(out[key])} like its default {out[key]!r}, got {value!r}")
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value, strict, f"{where}.{key}")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _kind(value) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


def _same_kind(default, value) -> bool:
    """Whether an override may replace `default` (a default of None accepts anything; a list of
    numbers takes numbers)."""
    if default is None:
        return True
    if _kind(default) != _kind(value):
        return False
    if _kind(default) == "a list" and default and all(_kind(d) == "a number" for d in default):
        return all(_kind(v) == "a number" for v in value)
    return True


def expand_dotted(changes: Mapping) -> dict:
    """{"a.b": 1} -> {"a": {"b": 1}} (nested; plain keys unchanged)."""
    out: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = str(key).partition(".")
        if rest:
            sub = out.setdefault(head, {})
            if not isinstance(sub, dict):
                raise KeyError(f"override {key!r} conflicts with a value given for {head!r}")
            sub.update(expand_dotted({rest: value}))
        elif isinstance(value, Mapping) and isinstance(out.get(head), dict):
            out[head].update(value)
        else:
            out[head] = value
    return out
