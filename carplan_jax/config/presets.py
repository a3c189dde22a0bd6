"""Presets by name (`configs/<name>.py`, via importlib), `.py` and `.json` files."""

from __future__ import annotations

import importlib
import pathlib
import runpy
from collections.abc import Sequence

from carplan_jax.config.schema import ExperimentConfig
from carplan_jax.config.serialize import from_json, override

# Presets are the modules `configs/<name>.py`; `cpu_v1` is the first version of
# `cpu` (what the shipped checkpoints were trained with).
PRESETS = ("paper", "cpu", "cpu_v1", "tiny")


def load_config(
    name_or_path: str = "paper", overrides: Sequence[str] = ()
) -> ExperimentConfig:
    """Loads a preset name (`PRESETS`), a `.py` file defining
    `get_config()`, or a `.json` file written by `to_json`; then applies
    `overrides`.

    A bare name that is not a preset resolves to `configs/<name>.py` when that
    exists; `configs/<preset>.py` outside a checkout resolves to the preset.
    """
    path = pathlib.Path(name_or_path)
    if name_or_path not in PRESETS and path.suffix == "" and not path.exists():
        candidate = pathlib.Path("configs") / f"{name_or_path}.py"
        if candidate.exists():
            name_or_path = str(candidate)
    elif path.suffix == ".py" and path.stem in PRESETS and not path.exists():
        name_or_path = path.stem
    if name_or_path in PRESETS:
        cfg = importlib.import_module(f"configs.{name_or_path}").get_config()
    else:
        path = pathlib.Path(name_or_path)
        if not path.exists():
            raise ValueError(
                f"config {name_or_path!r} is neither a preset {PRESETS} nor a file"
            )
        if path.suffix == ".json":
            cfg = from_json(path.read_text())
        elif path.suffix == ".py":
            cfg = runpy.run_path(str(path))["get_config"]()
        else:
            raise ValueError(f"config file {path} must be .py or .json")
    if not isinstance(cfg, ExperimentConfig):
        raise ValueError(f"config {name_or_path!r} is not an ExperimentConfig")
    return override(cfg, overrides)
