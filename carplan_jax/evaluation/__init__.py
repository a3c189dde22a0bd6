"""Closed-loop evaluation of CarPLAN inside the jitted waymax_lite rollout.

Modules: `closed_loop` (the CarPLAN actor, `evaluate_carplan`,
`evaluate_baseline`), `checkpoints` (`load_checkpoint`, with the prediction
head), `dev` (closed-loop validation on synthetic-dev, checkpoint selection),
`failures` (why failed episodes failed), `baselines` (the IDM route planner),
`postprocess` (hybrid rule-based candidate selection), `cost` (params, FLOPs,
plans/s), `episode_gif` (one episode as a GIF with its plans).
"""

from carplan_jax.evaluation import baselines, cost, postprocess
from carplan_jax.evaluation.checkpoints import load_checkpoint
from carplan_jax.evaluation.closed_loop import (
    BASELINES,
    ScenarioInputs,
    carplan_actor,
    evaluate_baseline,
    evaluate_carplan,
    log_plan_actor,
    reference_lines_only,
    scenario_inputs,
    select_candidate,
    split_params,
)
from carplan_jax.evaluation.dev import (
    DEV_SPLIT,
    SELECT_KEY,
    ClosedLoopValidator,
    DevSet,
    dev_scenarios,
    make_closed_loop_validator,
)
from carplan_jax.evaluation.episode_gif import render_episode_gif
from carplan_jax.evaluation.failures import (
    PLAN_CHECK_STEPS,
    failure_breakdown,
    failure_table,
)

__all__ = [
    "BASELINES",
    "DEV_SPLIT",
    "PLAN_CHECK_STEPS",
    "SELECT_KEY",
    "ClosedLoopValidator",
    "DevSet",
    "ScenarioInputs",
    "baselines",
    "carplan_actor",
    "cost",
    "dev_scenarios",
    "evaluate_baseline",
    "evaluate_carplan",
    "failure_breakdown",
    "failure_table",
    "load_checkpoint",
    "log_plan_actor",
    "make_closed_loop_validator",
    "postprocess",
    "reference_lines_only",
    "render_episode_gif",
    "scenario_inputs",
    "select_candidate",
    "split_params",
]
