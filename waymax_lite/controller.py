"""Trajectory tracking: turn a planned trajectory into bicycle actions, and an actor.

The controller maps a plan (future poses in the global frame, 0.1 s apart) to the
invertible bicycle model's action (acceleration, curvature) for the next step:

* longitudinal: the constant acceleration that covers the along-plan (arc length)
  distance to the plan point `horizon_s` ahead in exactly `horizon_s` seconds,
  `a = 2 (s - v tau) / tau^2`; position feedback and the speed profile in one term,
  smooth because tau >> dt;
* lateral: pure pursuit on the plan point at lookahead `L = clip(v * t_look, L_min,
  L_max)`: `kappa = 2 sin(alpha) / L`, alpha the bearing of that point in the
  vehicle frame; zero when the plan stays within `stop_radius_m` of the vehicle.

Both are clipped to the bicycle model's limits. `planning_actor` wraps any pure
`plan_fn(params, state, rng) -> (Plan, extra)` as an SDC actor that replans every
`replan_every` steps and tracks its last plan in between; with `pass_previous`
the plan function also sees its previous plan (e.g. to keep consecutive plans
consistent).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from waymax_lite import agents, datatypes, dynamics, geometry


@struct.dataclass
class Plan:
    """A planned SDC trajectory in the global frame.

    Attributes:
      xy: `(H, 2)` positions at t + 0.1 s, ..., t + H * 0.1 s.
      yaw: `(H,)` headings.
      valid: `()` bool; an invalid plan makes the controller brake to a stop.
    """

    xy: jax.Array  # [H, 2]
    yaw: jax.Array  # [H]
    valid: jax.Array  # [] bool


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Tracking gains; see the module docstring for the control law."""

    horizon_s: float = 1.0
    lookahead_time_s: float = 0.8
    min_lookahead_m: float = 3.0
    max_lookahead_m: float = 25.0
    stop_radius_m: float = 0.5
    max_accel: float = 6.0
    max_curvature: float = 0.3
    dt: float = datatypes.DT

    def __post_init__(self):
        if self.horizon_s < self.dt:
            raise ValueError("ControllerConfig.horizon_s must be >= dt")
        if not 0 < self.min_lookahead_m <= self.max_lookahead_m:
            raise ValueError("need 0 < min_lookahead_m <= max_lookahead_m")


def track(
    pose: jax.Array,
    speed: jax.Array,
    plan: Plan,
    offset: jax.Array | int = 0,
    config: ControllerConfig = ControllerConfig(),
) -> tuple[jax.Array, jax.Array]:
    """Bicycle controls that follow `plan` from the current pose.

    Args:
      pose: `(3,)` current (x, y, yaw).
      speed: `()` current speed.
      plan: the plan made `offset` steps ago.
      offset: steps elapsed since the plan was made (0 = made now).
      config: gains and limits.

    Returns:
      `(accel, curvature)`, scalars clipped to the model's limits.
    """
    horizon = plan.xy.shape[0]
    xy0, yaw0 = pose[:2], pose[2]
    steps_ahead = max(1, round(config.horizon_s / config.dt))
    idx = jnp.clip(offset + steps_ahead - 1, 0, horizon - 1)
    tau = (idx - offset + 1).astype(jnp.float32) * config.dt
    tau = jnp.maximum(tau, config.dt)
    # Along-plan distance from the vehicle to the target point: arc length of the
    # plan up to the target minus the vehicle's arc position (projection onto the
    # segment at its nearest plan point). Exact on curves, unlike a chord.
    seg = jnp.diff(plan.xy, axis=0)  # (H-1, 2)
    cum = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(jnp.linalg.norm(seg, axis=-1))])
    seg_dir = jnp.concatenate([seg, seg[-1:]], axis=0)
    seg_dir = seg_dir / jnp.maximum(
        jnp.linalg.norm(seg_dir, axis=-1, keepdims=True), 1e-6
    )
    d_plan = jnp.sum((plan.xy - xy0) ** 2, axis=-1)
    near = geometry.first_argmin(d_plan)
    s_vehicle = cum[near] + jnp.dot(xy0 - plan.xy[near], seg_dir[near])
    s = cum[idx] - s_vehicle
    accel = 2.0 * (s - speed * tau) / tau**2

    # Pure pursuit on the first remaining plan point at least L away.
    lookahead = jnp.clip(
        speed * config.lookahead_time_s, config.min_lookahead_m, config.max_lookahead_m
    )
    local = geometry.to_frame(plan.xy, xy0, yaw0)  # (H, 2)
    dist = jnp.linalg.norm(local, axis=-1)
    remaining = jnp.arange(horizon) >= offset
    far = remaining & (dist >= lookahead)
    target = jnp.where(
        far.any(),
        geometry.first_argmax(far),
        geometry.first_argmax(jnp.where(remaining, dist, -1.0)),
    )
    tgt, tgt_dist = local[target], dist[target]
    sin_alpha = tgt[1] / jnp.maximum(tgt_dist, 1e-6)
    curvature = jnp.where(
        tgt_dist > config.stop_radius_m,
        2.0 * sin_alpha / jnp.maximum(tgt_dist, 1e-6),
        0.0,
    )
    # No valid plan: brake as hard as allowed, keep straight.
    accel = jnp.where(plan.valid, accel, -config.max_accel)
    curvature = jnp.where(plan.valid, curvature, 0.0)
    accel = jnp.clip(accel, -config.max_accel, config.max_accel)
    curvature = jnp.clip(curvature, -config.max_curvature, config.max_curvature)
    return accel, curvature


@struct.dataclass
class PlanningActorState:
    """Carry of `planning_actor`: the last plan and the steps since it was made."""

    plan: Plan
    age: jax.Array  # [] int32
    extra: Any = None


PlanFn = Callable[[Any, datatypes.SimulatorState, jax.Array], tuple[Plan, Any]]


def planning_actor(
    plan_fn: PlanFn,
    horizon: int,
    replan_every: int = 1,
    config: ControllerConfig = ControllerConfig(),
    name: str = "planner",
    extra_init: Any = None,
    pass_previous: bool = False,
) -> agents.Actor:
    """An SDC actor that plans with `plan_fn` and tracks the plan with `track`.

    Args:
      plan_fn: pure `(params, state, rng) -> (Plan, extra)`; `extra` (e.g. scores,
        router choices) is kept in the actor state for recording.
      horizon: the plan length H.
      replan_every: replan every this many steps (1 = every 0.1 s); in between the
        last plan is tracked with its offset advanced.
      config: controller settings.
      name: actor name.
      extra_init: a pytree shaped like `extra`, used before the first plan.
      pass_previous: call `plan_fn(params, state, rng, previous)` with the
        actor's `PlanningActorState` before this replan: the last plan (its
        `valid` false before the first one), `age` = steps since it was made,
        and its `extra`.
    """
    if replan_every < 1:
        raise ValueError(f"replan_every must be >= 1, got {replan_every}")
    model = dynamics.InvertibleBicycleModel(
        max_accel=config.max_accel, max_steering=config.max_curvature, dt=config.dt
    )

    def init(rng, state):
        del rng, state
        empty = Plan(
            xy=jnp.zeros((horizon, 2), jnp.float32),
            yaw=jnp.zeros((horizon,), jnp.float32),
            valid=jnp.zeros((), bool),
        )
        # age = replan_every forces a plan at the first step.
        return PlanningActorState(
            plan=empty, age=jnp.asarray(replan_every, jnp.int32), extra=extra_init
        )

    def select_action(params, state, actor_state, rng):
        def replan(previous):
            if pass_previous:
                plan, extra = plan_fn(params, state, rng, previous)
            else:
                plan, extra = plan_fn(params, state, rng)
            return PlanningActorState(
                plan=plan, age=jnp.zeros((), jnp.int32), extra=extra
            )

        actor_state = jax.lax.cond(
            actor_state.age >= replan_every, replan, lambda s: s, actor_state
        )
        current = state.current_sim_trajectory  # (A, 1)
        sdc = state.object_metadata.sdc_index
        pose = jnp.stack([current.x[sdc, 0], current.y[sdc, 0], current.yaw[sdc, 0]])
        speed = jnp.hypot(current.vel_x[sdc, 0], current.vel_y[sdc, 0])
        accel, curvature = track(pose, speed, actor_state.plan, actor_state.age, config)
        num_objects = state.num_objects
        data = jnp.zeros((num_objects, 2), jnp.float32)
        data = data.at[sdc].set(jnp.stack([accel, curvature]))
        mask = agents.sdc_mask(state)
        action = datatypes.Action(data=data, valid=mask[:, None])
        update = model.compute_update(action, current)
        new_state = actor_state.replace(age=actor_state.age + 1)
        return agents.ActorOutput(
            update=update, is_controlled=mask, actor_state=new_state
        )

    return agents.Actor(init=init, select_action=select_action, name=name)
