"""Experiment configuration: the frozen schema, JSON round trips, presets.

cfg = load_config("cpu", ["model.num_experts=8"])   # preset + --set overrides
to_json(cfg) / from_json(text)                      # saved with every checkpoint
"""

from carplan_jax.config.presets import PRESETS, load_config
from carplan_jax.config.schema import (
    DATA_SOURCES,
    DPE_TARGETS,
    HISTORY_ENCODERS,
    ROUTERS,
    AugmentConfig,
    ExperimentConfig,
    FeatureConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
)
from carplan_jax.config.serialize import (
    PLANNING_SECTIONS,
    differences,
    from_dict,
    from_json,
    from_saved,
    override,
    to_dict,
    to_json,
)

__all__ = [
    "DATA_SOURCES",
    "DPE_TARGETS",
    "HISTORY_ENCODERS",
    "PLANNING_SECTIONS",
    "PRESETS",
    "ROUTERS",
    "AugmentConfig",
    "ExperimentConfig",
    "FeatureConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "differences",
    "from_dict",
    "from_json",
    "from_saved",
    "load_config",
    "override",
    "to_dict",
    "to_json",
]
