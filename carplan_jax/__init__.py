"""carplan_jax: the CarPLAN motion planner in JAX/Flax.

The embedding API is `policy` (`init`, `plan`, `select`, `policy`, `to_global`) over
`config.ExperimentConfig` presets; `features` / `reference_lines` build its inputs
from a `waymax_lite.SimulatorState`. Training (`train`, `checkpointing`, `data`) and
closed-loop evaluation (`evaluate`, `baselines`) import orbax and are loaded on
first use, so embedding the policy stays light.
"""

import importlib

from carplan_jax import config, features, losses, policy, reference_lines, types
from carplan_jax.config import ExperimentConfig, load_config
from carplan_jax.types import Features, PlannerOutput

_LAZY = (
    "ablate",
    "baselines",
    "checkpointing",
    "cost",
    "data",
    "evaluate",
    "optim",
    "parallel",
    "postprocess",
    "task",
    "train",
    "train_cli",
    "train_step",
)

__all__ = [
    "ExperimentConfig",
    "Features",
    "PlannerOutput",
    "config",
    "features",
    "load_config",
    "losses",
    "policy",
    "reference_lines",
    "types",
    *_LAZY,
]


def __getattr__(name):
    if name in _LAZY:
        return importlib.import_module(f"carplan_jax.{name}")
    raise AttributeError(f"module 'carplan_jax' has no attribute {name!r}")
