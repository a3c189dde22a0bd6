"""Hybrid post-processing: rule-based scoring of CarPLAN's top candidates.

CarPLAN follows PLUTO (and STR / PDM) here: the learned planner proposes, rules
dispose. For the `top_n` candidates by learned score and their proposals (the
speed profile laid on the reference line, `snap_to_reference`; the path driven
up to 1.2x faster, `speed_up`), each plan is
forward-simulated for `horizon` steps with the closed-loop controller
(`waymax_lite.controller.track`) and the bicycle model, against the other objects'
futures from the model's auxiliary prediction head (PLUTO's; exported beside
the policy) where it sees them, constant velocity elsewhere or without a head
(`object_tracks`). Each rollout is scored with the
kernels of nuPlan's closed-loop score (`waymax_lite.nuplan`):

  rule = NAC * DAC * (w_p progress + w_t TTC + w_c comfort) / (w_p + w_t + w_c)

* NAC: 0 after an at-fault contact with a vehicle or vulnerable road user, 0.5
  with a static object (a lateral contact counts as at fault: the planner cannot
  know whether it will straddle lanes);
* DAC: 0 if a corner goes more than `drivable_margin` beyond a road edge;
* progress: distance gained along the route line (the on-route reference line;
  the travelled distance when there is none), over the best candidate's;
* TTC: 0 if a constant-velocity projection (nuPlan's, from each object's state
  on its track at the checked step) collides within `ttc_threshold_s`;
* comfort: nuPlan's bounds on the simulated poses.

The selected plan maximises `rule + learned_weight * softmax(logits) +
consistency_weight * consistency`, so rules decide between safe and unsafe
candidates, and the learned score and the closeness to the plan being tracked
(which keeps the selection from flipping every 0.1 s) between equally safe
ones. Everything is jittable and vmappable; it runs inside the closed-loop
`lax.scan` (`evaluation.carplan_actor(post_process=...)`).

Modules: `config` (`PostProcessConfig`), `proposals` (snapped and re-timed
plans), `scoring` (forward simulation and rule scores), `select` (`select_plan`).
"""

from carplan_jax.evaluation.postprocess.config import FORECASTS, PostProcessConfig
from carplan_jax.evaluation.postprocess.proposals import (
    consistency,
    limit_acceleration,
    snap_to_reference,
    speed_up,
)
from carplan_jax.evaluation.postprocess.scoring import (
    local_road_edges,
    nearest_objects,
    object_tracks,
    score_rollouts,
    simulate_plan,
)
from carplan_jax.evaluation.postprocess.select import select_plan

__all__ = [
    "FORECASTS",
    "PostProcessConfig",
    "consistency",
    "limit_acceleration",
    "local_road_edges",
    "nearest_objects",
    "object_tracks",
    "score_rollouts",
    "select_plan",
    "simulate_plan",
    "snap_to_reference",
    "speed_up",
]
