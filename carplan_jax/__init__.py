"""carplan_jax: the CarPLAN motion planner in JAX/Flax.

The embedding API: `policy` (`load`, `init`, `plan`, `select`, `policy`,
`to_global`) over `config.ExperimentConfig` presets, and `features` (the
policy's inputs from a `waymax_lite.SimulatorState`). Importing the package
loads only these (no training code, no orbax): `training`, `evaluation`,
`data`, `studies`, `cli` and `checkpointing` load on first use.
"""

import importlib

from carplan_jax import config, features, policy, types
from carplan_jax.config import ExperimentConfig, load_config
from carplan_jax.types import Features, PlannerOutput

_LAZY = ("checkpointing", "cli", "data", "evaluation", "studies", "training")

__all__ = [
    "ExperimentConfig",
    "Features",
    "PlannerOutput",
    "config",
    "features",
    "load_config",
    "policy",
    "types",
    *_LAZY,
]


def __getattr__(name):
    if name in _LAZY:
        return importlib.import_module(f"carplan_jax.{name}")
    raise AttributeError(f"module 'carplan_jax' has no attribute {name!r}")
