"""Simulator stepping: `reset` (log warm-up) and `step` (the common update path).

Both functions accept a `SimulatorState` with any leading batch dims `(...)`
(per-scenario timesteps may differ) and work under jit and vmap.

Common update path, writing index t + 1:

- x, y, yaw, vel_x, vel_y come from the update for controlled rows and from
  log[t + 1] for the others;
- z, length, width, height are copied from the current sim step for every object
  (so z stays at its value at the end of the warm-up);
- timestamp_micros comes from log[t + 1];
- valid: a controlled object that is valid now stays valid; any other object gets
  `valid_now & log_valid[t + 1]`, or `log_valid[t + 1]` with object injection;
  with `invalid_action_removes_object` (the LatentDriver patch) a controlled row
  additionally needs `update.valid` (so an invalid action or sim-agent output
  removes the object, and a controlled object that is invalid now never appears).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from waymax_lite.datatypes import (
    CURRENT_INDEX,
    SimulatorState,
    Trajectory,
    TrajectoryUpdate,
)

_POSE_FIELDS = ("x", "y", "yaw", "vel_x", "vel_y")
_KEEP_FIELDS = ("z", "length", "width", "height")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Options of the common update path.

    Attributes:
      allow_object_injection: objects that are not (controlled and valid) take
        their validity from log[t + 1], so objects appearing in the log after the
        warm-up enter the simulation (Waymax `allow_new_objects_after_warmup`).
      invalid_action_removes_object: `valid_next &= update.valid` for controlled
        rows (LatentDriver behaviour).
    """

    allow_object_injection: bool = True
    invalid_action_removes_object: bool = True


def reset(state: SimulatorState, init_steps: int = CURRENT_INDEX + 1) -> SimulatorState:
    """Warm-up with the log: sim = log for t < init_steps, sentinels after.

    Args:
      state: `(...)` batch of states; its current sim contents are ignored.
      init_steps: number of logged steps copied (11 -> timestep 10).

    Returns:
      The state at `timestep = init_steps - 1` (shape `(...)`).
    """
    log = state.log_trajectory
    keep = jnp.arange(log.num_timesteps) < init_steps  # (T,)

    def copy(name, value):
        if name == "valid":
            return value & keep
        return jnp.where(keep, value, jnp.asarray(-1, value.dtype))

    sim = Trajectory(
        **{f.name: copy(f.name, getattr(log, f.name)) for f in _traj_fields()}
    )
    timestep = jnp.full(state.shape, init_steps - 1, jnp.int32)
    return state.replace(sim_trajectory=sim, timestep=timestep)


def _traj_fields():
    return dataclasses.fields(Trajectory)


def next_trajectory(
    current: Trajectory,
    log_next: Trajectory,
    update: TrajectoryUpdate,
    is_controlled: jax.Array,
    config: SimConfig = SimConfig(),
) -> Trajectory:
    """The sim poses at t + 1 from the current sim and the next log step.

    Args:
      current: `(..., A, 1)` sim at t.
      log_next: `(..., A, 1)` log at t + 1.
      update: `(..., A, 1)` merged actor output.
      is_controlled: `(..., A)` bool.
      config: validity options.

    Returns:
      `(..., A, 1)` sim at t + 1.
    """
    ctrl = is_controlled[..., None]
    fields = {}
    for name in _POSE_FIELDS:
        fields[name] = jnp.where(ctrl, getattr(update, name), getattr(log_next, name))
    for name in _KEEP_FIELDS:
        fields[name] = getattr(current, name)
    fields["timestamp_micros"] = log_next.timestamp_micros
    keeps = ctrl & current.valid
    if config.allow_object_injection:
        other = log_next.valid
    else:
        other = current.valid & log_next.valid
    valid = keeps | other
    if config.invalid_action_removes_object:
        valid = valid & (update.valid | ~ctrl)
    fields["valid"] = valid
    return Trajectory(**fields)


def _write_step(traj: Trajectory, step: Trajectory, index: jax.Array) -> Trajectory:
    """Writes `step (A, 1)` at time `index ()` of an unbatched `traj (A, T)`."""
    return jax.tree.map(
        lambda full, s: jax.lax.dynamic_update_slice_in_dim(
            full, s.astype(full.dtype), index, axis=-1
        ),
        traj,
        step,
    )


def step(
    state: SimulatorState,
    update: TrajectoryUpdate,
    is_controlled: jax.Array,
    config: SimConfig = SimConfig(),
) -> SimulatorState:
    """Advances the state by one step through the common update path.

    Args:
      state: `(...)` states at timestep t (must satisfy t + 1 < T).
      update: `(..., A, 1)` next poses of the controlled objects (other rows are
        ignored); see `agents.merge_actor_outputs`.
      is_controlled: `(..., A)` bool, the rows taken from `update`.
      config: validity options (static).

    Returns:
      The state at t + 1 with `sim_trajectory[..., t + 1]` written.
    """
    t = state.timestep
    current = state.sim_trajectory.at(t)
    log_next = state.log_trajectory.at(t + 1)
    new = next_trajectory(current, log_next, update, is_controlled, config)
    write = _write_step
    for _ in range(len(state.shape)):
        write = jax.vmap(write)
    sim = write(state.sim_trajectory, new, t + 1)
    return state.replace(sim_trajectory=sim, timestep=t + 1)
