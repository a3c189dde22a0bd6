"""Loading trained policies for evaluation (with the prediction head)."""

from __future__ import annotations

import os
from typing import Any

from carplan_jax import checkpointing, policy
from carplan_jax.config import ExperimentConfig

__all__ = ["load_checkpoint"]


def load_checkpoint(
    path: str | os.PathLike, predictor: bool = False
) -> tuple[Any, ExperimentConfig]:
    """Policy params and config of a policy export or a training workdir.

    `policy.load`, plus, with `predictor`, the prediction head: returns
    `{'policy': ..., 'predictor': ... | None}` (None when the export has none),
    which `carplan_actor` / `evaluate_carplan` accept.
    """
    export = policy.export_dir(path)
    params, config = policy.load(export)
    if predictor:
        params = {"policy": params, "predictor": checkpointing.load_predictor(export)}
    return params, config
