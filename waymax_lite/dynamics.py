"""Dynamics models: actions -> next poses (forward) and logged poses -> actions.

Each model is a frozen (hashable, so jit-static) dataclass with

- `action_dim`: size of the last axis of `Action.data`;
- `compute_update(action, trajectory) -> TrajectoryUpdate`: the next pose of every
  object from its current pose `trajectory (..., A, 1)` and `action (..., A, D)`;
- `inverse(trajectory, timestep) -> Action`: the action that takes step `timestep`
  of `trajectory (..., A, T)` to step `timestep + 1`.

Everything is elementwise over arbitrary leading dims `(...)` and works under
jit/vmap. The simulator writes an update into the state (see `simulator.step`);
these models never touch a `SimulatorState`.

Models:

- `InvertibleBicycleModel`: (acceleration [m/s^2], steering curvature [1/m]).
- `DeltaGlobal`: (dx, dy, dyaw) in the global frame per step.
- `DeltaLocal`: (dx, dy, dyaw) in the object's current frame per step.
- `StateDynamics`: (x, y, yaw, vel_x, vel_y) set directly (what sim agents emit).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from waymax_lite import geometry
from waymax_lite.datatypes import Action, Trajectory, TrajectoryUpdate

# Below this speed [m/s] the bicycle inverse sets the curvature to 0 and uses the
# logged yaw instead of the velocity heading.
_BICYCLE_MIN_SPEED = 0.6


def _pair(trajectory: Trajectory, timestep) -> tuple[Trajectory, Trajectory]:
    """Steps `timestep` and `timestep + 1` of `(..., A, T)`, each `(..., A, 1)`."""
    t = jnp.asarray(timestep, jnp.int32)
    return trajectory.at(t), trajectory.at(t + 1)


def _speed(traj: Trajectory) -> jax.Array:
    return jnp.hypot(traj.vel_x, traj.vel_y)


def bicycle_inverse_controls(
    traj_t: Trajectory, traj_next: Trajectory, dt: float = 0.1
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Unclipped bicycle controls that take `traj_t` to `traj_next`.

    a = (|v1| - |v0|) / dt; target yaw = velocity heading of `traj_next`, or its
    box yaw when |v1| <= 0.6 m/s; kappa = wrap(target - yaw0) / (|v0| dt + a dt^2/2),
    and kappa = 0 when |v0| < 0.6 or |v1| < 0.6 m/s. Invalid pairs get 0.

    Args:
      traj_t: `(..., A, 1)` poses at t.
      traj_next: `(..., A, 1)` poses at t + 1.
      dt: step length [s].

    Returns:
      `(accel, curvature, valid)`, each `(..., A, 1)`; not clipped to any limit
      (the kinematic-infeasibility metric thresholds these).
    """
    v0 = _speed(traj_t)
    v1 = _speed(traj_next)
    valid = traj_t.valid & traj_next.valid
    accel = (v1 - v0) / dt
    target_yaw = jnp.where(
        v1 > _BICYCLE_MIN_SPEED,
        jnp.arctan2(traj_next.vel_y, traj_next.vel_x),
        traj_next.yaw,
    )
    dist = v0 * dt + 0.5 * accel * dt**2  # = (v0 + v1) dt / 2 >= 0
    moving = (v0 >= _BICYCLE_MIN_SPEED) & (v1 >= _BICYCLE_MIN_SPEED)
    safe_dist = jnp.where(moving, dist, 1.0)
    curvature = jnp.where(
        moving, geometry.wrap_angle(target_yaw - traj_t.yaw) / safe_dist, 0.0
    )
    accel = jnp.where(valid, accel, 0.0)
    curvature = jnp.where(valid, curvature, 0.0)
    return accel, curvature, valid


@dataclasses.dataclass(frozen=True)
class InvertibleBicycleModel:
    """Kinematic bicycle with (acceleration, curvature) actions.

    Forward (v = |vel|, theta = current yaw, a and kappa clipped to the limits):
      x' = x + vx dt + a cos(theta) dt^2 / 2,  y' likewise with sin;
      theta' = wrap(theta + kappa (v dt + a dt^2 / 2));  v' = v + a dt (no clamp);
      vel' = v' (cos theta', sin theta');  valid = trajectory.valid & action.valid.

    Attributes:
      dt: step length [s].
      max_accel: |a| limit [m/s^2].
      max_steering: |kappa| limit [1/m].
      normalize_actions: actions live in [-1, 1] and are scaled by the limits
        (`inverse` then returns normalized actions too).
    """

    dt: float = 0.1
    max_accel: float = 6.0
    max_steering: float = 0.3
    normalize_actions: bool = False

    @property
    def action_dim(self) -> int:
        return 2

    def _limits(self) -> jax.Array:
        return jnp.asarray([self.max_accel, self.max_steering], jnp.float32)

    def compute_update(
        self, action: Action, trajectory: Trajectory
    ) -> TrajectoryUpdate:
        """Next poses from `action (..., A, 2)` and `trajectory (..., A, 1)`."""
        limits = self._limits()
        if self.normalize_actions:
            data = jnp.clip(action.data, -1.0, 1.0) * limits
        else:
            data = jnp.clip(action.data, -limits, limits)
        accel, kappa = data[..., 0:1], data[..., 1:2]
        dt = self.dt
        cos, sin = jnp.cos(trajectory.yaw), jnp.sin(trajectory.yaw)
        speed = _speed(trajectory)
        x = trajectory.x + trajectory.vel_x * dt + 0.5 * accel * cos * dt**2
        y = trajectory.y + trajectory.vel_y * dt + 0.5 * accel * sin * dt**2
        yaw = geometry.wrap_angle(
            trajectory.yaw + kappa * (speed * dt + 0.5 * accel * dt**2)
        )
        new_speed = speed + accel * dt
        return TrajectoryUpdate(
            x=x,
            y=y,
            yaw=yaw,
            vel_x=new_speed * jnp.cos(yaw),
            vel_y=new_speed * jnp.sin(yaw),
            valid=trajectory.valid & action.valid,
        )

    def inverse(self, trajectory: Trajectory, timestep) -> Action:
        """Clipped (a, kappa) taking step `timestep` to `timestep + 1`.

        Args:
          trajectory: `(..., A, T)`.
          timestep: scalar or `(...)` int.

        Returns:
          `Action` with data `(..., A, 2)` (0 where invalid), valid `(..., A, 1)`.
        """
        cur, nxt = _pair(trajectory, timestep)
        accel, kappa, valid = bicycle_inverse_controls(cur, nxt, self.dt)
        data = jnp.concatenate([accel, kappa], axis=-1)
        limits = self._limits()
        data = jnp.clip(data, -limits, limits)
        if self.normalize_actions:
            data = data / limits
        return Action(data=data, valid=valid)


@dataclasses.dataclass(frozen=True)
class DeltaGlobal:
    """(dx, dy, dyaw) per step in the global frame.

    Forward: x' = x + dx, y' = y + dy, yaw' = yaw + dyaw (neither wrapped nor
    clipped), vel = (dx, dy) / dt, valid = action.valid (the current validity is
    not consulted, as upstream; the simulator's validity rules handle it).
    Inverse: consecutive differences, dyaw wrapped, each clipped to its limit.

    Attributes:
      dt: step length [s].
      max_dx, max_dy: |dx|, |dy| limits of `inverse` [m].
      max_dyaw: |dyaw| limit of `inverse` [rad].
    """

    dt: float = 0.1
    max_dx: float = 6.0
    max_dy: float = 6.0
    max_dyaw: float = math.pi

    @property
    def action_dim(self) -> int:
        return 3

    def _limits(self) -> jax.Array:
        return jnp.asarray([self.max_dx, self.max_dy, self.max_dyaw], jnp.float32)

    def compute_update(
        self, action: Action, trajectory: Trajectory
    ) -> TrajectoryUpdate:
        """Next poses from `action (..., A, 3)` and `trajectory (..., A, 1)`."""
        dx, dy, dyaw = (action.data[..., i : i + 1] for i in range(3))
        return TrajectoryUpdate(
            x=trajectory.x + dx,
            y=trajectory.y + dy,
            yaw=trajectory.yaw + dyaw,
            vel_x=dx / self.dt,
            vel_y=dy / self.dt,
            valid=action.valid,
        )

    def _global_deltas(self, trajectory: Trajectory, timestep):
        cur, nxt = _pair(trajectory, timestep)
        dxy = jnp.concatenate([nxt.x - cur.x, nxt.y - cur.y], axis=-1)  # (..., A, 2)
        dyaw = geometry.wrap_angle(nxt.yaw - cur.yaw)
        return cur, dxy, dyaw, cur.valid & nxt.valid

    def _finish(self, dxy, dyaw, valid) -> Action:
        data = jnp.concatenate([dxy, dyaw], axis=-1)
        limits = self._limits()
        data = jnp.where(valid, jnp.clip(data, -limits, limits), 0.0)
        return Action(data=data, valid=valid)

    def inverse(self, trajectory: Trajectory, timestep) -> Action:
        """Global deltas from step `timestep` to `timestep + 1` of `(..., A, T)`."""
        _, dxy, dyaw, valid = self._global_deltas(trajectory, timestep)
        return self._finish(dxy, dyaw, valid)


@dataclasses.dataclass(frozen=True)
class DeltaLocal(DeltaGlobal):
    """(dx, dy, dyaw) per step in the object's current frame (x forward, y left).

    Forward rotates (dx, dy) by the current yaw, applies `DeltaGlobal`, and ANDs
    the current validity. Inverse rotates the global deltas by -yaw_t.
    """

    def compute_update(
        self, action: Action, trajectory: Trajectory
    ) -> TrajectoryUpdate:
        """Next poses from `action (..., A, 3)` and `trajectory (..., A, 1)`."""
        dxy = geometry.rotate(action.data[..., :2], trajectory.yaw[..., 0])
        data = jnp.concatenate([dxy, action.data[..., 2:3]], axis=-1)
        update = super().compute_update(Action(data, action.valid), trajectory)
        return update.replace(valid=update.valid & trajectory.valid)

    def inverse(self, trajectory: Trajectory, timestep) -> Action:
        """Local deltas from step `timestep` to `timestep + 1` of `(..., A, T)`."""
        cur, dxy, dyaw, valid = self._global_deltas(trajectory, timestep)
        local = geometry.rotate(dxy, -cur.yaw[..., 0])
        return self._finish(local, dyaw, valid)


@dataclasses.dataclass(frozen=True)
class StateDynamics:
    """Actions are the next state (x, y, yaw, vel_x, vel_y) itself."""

    @property
    def action_dim(self) -> int:
        return 5

    def compute_update(
        self, action: Action, trajectory: Trajectory
    ) -> TrajectoryUpdate:
        """`action (..., A, 5)` as the update; `trajectory` is not used."""
        del trajectory
        x, y, yaw, vel_x, vel_y = (action.data[..., i : i + 1] for i in range(5))
        return TrajectoryUpdate(
            x=x, y=y, yaw=yaw, vel_x=vel_x, vel_y=vel_y, valid=action.valid
        )

    def inverse(self, trajectory: Trajectory, timestep) -> Action:
        """The pose at `timestep + 1` as an action; valid = valid at t + 1."""
        nxt = trajectory.at(jnp.asarray(timestep, jnp.int32) + 1)
        data = jnp.concatenate([nxt.x, nxt.y, nxt.yaw, nxt.vel_x, nxt.vel_y], axis=-1)
        return Action(data=data, valid=nxt.valid)
