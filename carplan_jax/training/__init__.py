"""Training CarPLAN: the loop, the pure train step, losses, optimiser, checkpoints.

  train(config, workdir)            # runs or resumes a run (`loop`)

Modules: `loop` (the run: validation, checkpoints, exports, resume), `step`
(the pure jitted `train_step`), `state` (the train-state pytree), `task` (what a
run trains: model, loss, data, validation), `losses`, `drivable` (the
drivable-area cost), `augment` (state perturbation), `optim`, `parallel`
(devices, mesh, shardings), `provenance` (what produced a run), `xla_options`.
"""

from carplan_jax.training.loop import (
    NonFiniteLossError,
    TrainingError,
    export_selected_policy,
    logged_validation,
    selection_metric,
    train,
)

__all__ = [
    "NonFiniteLossError",
    "TrainingError",
    "export_selected_policy",
    "logged_validation",
    "selection_metric",
    "train",
]
