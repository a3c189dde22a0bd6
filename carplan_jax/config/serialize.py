"""Configs as JSON-ready dicts, and dotted `key=value` overrides (the CLI's `--set`)."""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Sequence
from typing import Any

from carplan_jax.config.schema import ExperimentConfig


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready nested dict of a config dataclass (tuples become lists).

    Equal to `json.loads(to_json(cfg))`: what a checkpoint's `config.json`
    holds, so saved and current configs compare with `==`.
    """
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def differences(
    saved: dict[str, Any], current: dict[str, Any], prefix: str = ""
) -> list[tuple[str, Any, Any]]:
    """`(dotted key, saved value, current value)` of every differing leaf."""
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key, "<missing>"), current.get(key, "<missing>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(differences(a, b, name + "."))
        elif a != b:
            out.append((name, a, b))
    return out


def to_json(cfg: Any) -> str:
    """`to_dict` as indented JSON."""
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(data: dict[str, Any], cls: type = ExperimentConfig) -> Any:
    """Inverse of `to_dict`; raises ValueError on unknown keys.

    Missing keys keep their defaults, so configs saved by older code still load.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__} expects a dict, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} keys {unknown}; valid keys: {sorted(names)}"
        )
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(value, hint)
        else:
            kwargs[key] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def from_json(text: str) -> ExperimentConfig:
    """Parses `to_json` output."""
    return from_dict(json.loads(text))


def _parse_value(raw: str, current: Any, where: str) -> Any:
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where} expects true/false, got {raw!r}")
        return value
    if isinstance(current, float) and isinstance(value, int):
        return float(value)
    if isinstance(current, str) and not isinstance(value, str):
        return raw
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)  # JSON has no tuples; keep the config hashable
    return value


def override(cfg: Any, overrides: Sequence[str]) -> Any:
    """Applies dotted `key=value` overrides, e.g. `["model.num_experts=8"]`.

    Values are parsed as JSON (`8`, `0.5`, `true`, `"x"`), falling back to the raw
    string (`model.top_k=all`). Raises ValueError on unknown keys or bad values;
    the resulting config is re-validated.
    """
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        cfg = _override_one(cfg, parts, raw.strip(), key.strip())
    return cfg


def _override_one(cfg: Any, parts: list[str], raw: str, full_key: str) -> Any:
    names = [f.name for f in dataclasses.fields(cfg)]
    head = parts[0]
    if head not in names:
        raise ValueError(
            f"unknown config key {full_key!r}: {type(cfg).__name__} has no field "
            f"{head!r} (valid: {names})"
        )
    current = getattr(cfg, head)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"unknown config key {full_key!r}: {head!r} is a leaf")
        return dataclasses.replace(
            cfg, **{head: _override_one(current, parts[1:], raw, full_key)}
        )
    if dataclasses.is_dataclass(current):
        raise ValueError(f"config key {full_key!r} names a section, not a value")
    return dataclasses.replace(cfg, **{head: _parse_value(raw, current, full_key)})


# Sections a checkpoint's config needs to plan; `optim` / `train` are
# training-only and may hold fields of another code version.
PLANNING_SECTIONS = ("model", "features", "loss")


def from_saved(data: dict[str, Any]) -> ExperimentConfig:
    """The experiment config saved with a checkpoint, for planning.

    Keeps the sections `PLANNING_SECTIONS` (missing fields take their
    defaults, so configs saved by older code load) and ignores the others.
    """
    return from_dict({k: v for k, v in data.items() if k in PLANNING_SECTIONS})
