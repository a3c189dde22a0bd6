"""Settings of the hybrid post-processing (`PostProcessConfig`)."""

from __future__ import annotations

import dataclasses

FORECASTS = ("predicted", "constant_velocity")


@dataclasses.dataclass(frozen=True)
class PostProcessConfig:
    """Settings of the hybrid post-processing.

    The defaults and what each setting does to AR / CR / CLS on synthetic-dev
    are in docs/carplan.md (hybrid post-processing).

    Attributes:
      top_n: candidates (by learned score) that are simulated and scored, each
        with its proposals (snapped, sped up).
      horizon: simulated steps (40 = 4 s).
      check_every: steps between collision checks.
      slow_check_every: steps between the costlier TTC and drivable checks.
      num_agents: nearest objects taken into account.
      num_edge_pairs: road-edge samples (with their predecessors) nearest to the
        candidates that the drivable check searches, out of the prefiltered set.
      drivable_margin: [m] a corner this far beyond a road edge fails DAC; the
        default -0.3 asks for 0.3 m inside, because the offroad metric's side
        test (nearest edge sample) flips by a few decimetres near the edge.
      ttc_threshold_s: TTC below this fails the term (nuPlan: 0.95 s).
      ttc_horizon_s: projection horizon of the TTC check (only < threshold
        matters).
      collision_margin_m: [m] the SDC's box is grown by this much on every side
        in the collision check (0 = the plain nuPlan check).
      collision_margin_per_s: [m/s] and by this much more per second of
        look-ahead, since the forecasts of the other agents (and the
        controller's tracking) drift with time.
      agent_time_margin: each other object's box is lengthened at both ends
        by the distance it covers in this fraction of the look-ahead time (at
        4 s ahead, 0.1 = +-0.4 s of its travel): the forecasts err mostly in
        timing along the agent's path. 0 = off.
      vru_accel: [m/s^2] pedestrians' and cyclists' boxes grow on every side
        by the distance they could cover from rest at this acceleration,
        `min(vru_accel tau^2 / 2, vru_reach_m)` at look-ahead `tau`: a road
        user standing at the kerb may start to cross. 0 = off.
      vru_reach_m: [m] the cap of that growth.
      min_progress_m: below this best progress, every candidate's progress is 1.
      weights: (progress, TTC, comfort) weights (nuPlan: 5, 5, 2).
      learned_weight: weight of the learned softmax score.
      snap_to_reference: also score each top candidate's speed profile laid on
        its own reference line (`snap_to_reference`), PDM-style proposals that
        keep the learned timing but the lane's geometry.
      snap_blend_s: [s] the snapped proposal's lateral offset from the line
        fades out over this time (it starts at the SDC's pose).
      consistency_weight: weight of the temporal-consistency score: candidates
        close to the previous plan (over `consistency_steps`, at the same
        times) are preferred, so the selection does not flip between similar
        candidates from one step to the next (each flip is a jolt of
        acceleration or yaw rate). 0 = off; needs the previous plan.
      consistency_steps: compared steps (20 = the first 2 s).
      consistency_scale_m: [m] mean distance at which the score is exp(-1).
      max_plan_accel: [m/s^2] re-time every candidate (and proposal) along its
        own path so that it never speeds up faster than this
        (`limit_acceleration`); braking is left as planned. None = off (it
        lifts comfort but costs progress, and so AR).
      speed_factors: for each factor f, the top-N candidates are also scored
        re-timed along their own paths at up to f times their speed
        (`speed_up`, PDM-style speed proposals with the learned geometry), so
        the progress term can pick a faster safe plan when the model is
        cautious (AR counts an episode below 95 % of the log's progress as a
        partial miss). () = off.
      speed_ramp_s: [s] the time over which a speed proposal's rate ramps from
        1 to f (it starts at the candidate's own speed).
      speed_progress_cap: the best progress that normalises the progress term
        is the learned candidates' (and their snapped proposals'), so a speed
        proposal scores at most as much progress as the furthest of them, and
        it ranks just below its own candidate on a tie: it can lift a cautious
        candidate up to what another learned candidate already reaches, but
        never push the car past all of them. Off by default (it trades AR for
        CLS).
      fallback_brake: [m/s^2] when the rules reject every scored plan (all
        rule scores 0), drive the learned top candidate's path braked to a
        stop at this deceleration (`speed_up` with factor 0) instead of the
        learned order's favourite: with nothing safe left, the least harmful
        choice is to slow down. Only when every scored plan's first at-fault
        contact is within `fallback_within_s` (a contact forecast further
        ahead is often a false alarm, and braking for it costs progress).
        None = off.
      fallback_within_s: [s] see `fallback_brake`.
      agent_forecast: how the other objects move in the simulated horizon:
        'predicted' follows the model's auxiliary prediction head
        (`policy.forecast_agents`) for the agents the model sees, and constant
        velocity for the rest; 'constant_velocity' projects every object at
        its current velocity. 'predicted' falls back to constant velocity when
        the checkpoint has no prediction head (`checkpointing.load_predictor`
        returns None).
      forecast_blend_s: [s] a predicted track fades in from constant velocity
        over this time (smoothstep), since the latter is the closer one over
        the first second.
    """

    top_n: int = 4
    horizon: int = 40
    check_every: int = 2
    slow_check_every: int = 4
    num_agents: int = 32
    num_edge_pairs: int = 256
    drivable_margin: float = -0.3
    ttc_threshold_s: float = 0.95
    ttc_horizon_s: float = 1.0
    collision_margin_m: float = 0.0
    collision_margin_per_s: float = 0.0
    agent_time_margin: float = 0.0
    vru_accel: float = 0.0
    vru_reach_m: float = 3.0
    min_progress_m: float = 5.0
    weights: tuple[float, float, float] = (5.0, 5.0, 2.0)
    learned_weight: float = 0.3
    snap_to_reference: bool = True
    snap_blend_s: float = 3.0
    consistency_weight: float = 0.1
    consistency_steps: int = 20
    consistency_scale_m: float = 1.0
    max_plan_accel: float | None = None
    speed_factors: tuple[float, ...] = (1.2,)
    speed_ramp_s: float = 2.0
    speed_progress_cap: bool = False
    fallback_brake: float | None = 4.0
    fallback_within_s: float = 2.0
    agent_forecast: str = "predicted"
    forecast_blend_s: float = 2.0

    def __post_init__(self):
        if min(self.top_n, self.check_every, self.slow_check_every) < 1 or (
            self.horizon < 2
        ):
            raise ValueError("PostProcessConfig needs top_n >= 1, horizon >= 2")
        if self.agent_forecast not in FORECASTS:
            raise ValueError(
                f"PostProcessConfig.agent_forecast must be one of {FORECASTS}, "
                f"got {self.agent_forecast!r}"
            )
