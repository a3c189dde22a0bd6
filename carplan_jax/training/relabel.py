"""Training samples from the states a policy visits (DAgger-style relabelling).

A policy trained on logged states never sees the states its own mistakes lead
to. Here a policy is rolled out closed loop (the evaluation's rollout:
`waymax_lite.rollout` with `evaluation.carplan_actor`), and every visited
state at the chosen steps becomes a training sample whose target returns from
there to the logged route:

- the SDC's target is its logged future from the log step `k*` nearest the
  visited position (within `align_window` steps of the visited step), so a
  policy that lags or leads its log is neither asked to jump ahead nor to wait,
  re-fitted by `augment.blend_to_log` to start at the visited pose and speed
  and to rejoin the log after `blend_horizon`;
- the other objects' futures are what they did in the rollout (reactive IDM
  agents respond to the policy), so the prediction and DPE targets describe
  the scene the policy is in;
- the features are those the policy saw: the simulated history.

A visited state is kept only when the SDC is valid, within `max_offset_m` and
`max_heading_rad` of its aligned log pose, and at least `min_future_steps` of
the aligned log future remain (a state far off the route has no human target).

`relabel` works on one rolled-out state and one step (jittable); `visited_samples`
rolls a policy out over scenes and returns the kept samples as a `types.Batch`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import features as _features
from carplan_jax import types
from carplan_jax.config import ExperimentConfig
from carplan_jax.features.build import future
from carplan_jax.training import augment
from waymax_lite import datatypes, evaluation, geometry

__all__ = ["RelabelConfig", "relabel", "relabel_many", "visited_samples"]


@dataclasses.dataclass(frozen=True)
class RelabelConfig:
    """Which visited states become samples, and how their targets are made.

    Attributes:
      first_step, last_step, stride: the visited steps `first_step,
        first_step + stride, ... <= last_step` (WOMD time indices; a rollout
        starts at 10).
      align_window: the aligned log step is searched within this many steps of
        the visited step.
      max_offset_m, max_heading_rad: a visited state farther from its aligned
        log pose is not kept.
      min_future_steps: valid aligned log future steps a kept state needs.
      blend_horizon: the target rejoins the log after this [s].
    """

    first_step: int = 15
    last_step: int = 60
    stride: int = 5
    align_window: int = 30
    max_offset_m: float = 4.0
    max_heading_rad: float = 0.8
    min_future_steps: int = 30
    blend_horizon: float = 3.0

    def __post_init__(self):
        if not 0 <= self.first_step <= self.last_step:
            raise ValueError("RelabelConfig needs 0 <= first_step <= last_step")
        if self.stride < 1 or self.align_window < 0 or self.min_future_steps < 1:
            raise ValueError(
                "RelabelConfig needs stride >= 1, align_window >= 0, "
                "min_future_steps >= 1"
            )
        if (
            self.max_offset_m <= 0
            or self.max_heading_rad <= 0
            or self.blend_horizon <= 0
        ):
            raise ValueError(
                "RelabelConfig.max_offset_m, max_heading_rad and blend_horizon "
                "must be > 0"
            )

    @property
    def steps(self) -> tuple[int, ...]:
        return tuple(range(self.first_step, self.last_step + 1, self.stride))


def _aligned_step(log_xy, log_valid, xy, t, window):
    """The valid log step within `window` of `t` nearest to `xy` (t if none)."""
    k = jnp.arange(log_xy.shape[0])
    d = jnp.linalg.norm(log_xy - xy, axis=-1)
    ok = log_valid & (jnp.abs(k - t) <= window)
    return jnp.where(ok.any(), jnp.argmin(jnp.where(ok, d, jnp.inf)), t)


def relabel(
    state: datatypes.SimulatorState,
    t: jax.Array | int,
    horizon: int,
    config: RelabelConfig = RelabelConfig(),
) -> tuple[datatypes.SimulatorState, dict[str, jax.Array]]:
    """One visited state as a training state (unbatched, jittable).

    Args:
      state: a rolled-out state: `sim_trajectory` holds the simulated poses up
        to at least `t + horizon` where the rollout reached them.
      t: the visited step.
      horizon: target steps T (the model's `num_future`).
      config: the relabelling settings.

    Returns:
      `(state_t, info)`: `state_t` at `timestep = t`, whose `log_trajectory`
      holds the relabelled SDC future at `t + 1 .. t + T` and, for every other
      object, its simulated trajectory; `features.build_batch_item(state_t,
      ...)` is then the sample. `info`: `keep` bool, `aligned_step` k*,
      `offset_m` and `heading_error` to the aligned log pose, `future_steps`
      (valid target steps within the state's arrays).
    """
    t = jnp.asarray(t, jnp.int32)
    sim, log = state.sim_trajectory, state.log_trajectory
    sdc = state.object_metadata.sdc_index
    num_t = log.num_timesteps
    log_xy = jnp.stack([log.x[sdc], log.y[sdc]], -1)  # (T_all, 2)
    xy = jnp.stack([sim.x[sdc, t], sim.y[sdc, t]])
    yaw = sim.yaw[sdc, t]
    speed = jnp.hypot(sim.vel_x[sdc, t], sim.vel_y[sdc, t])
    k = _aligned_step(log_xy, log.valid[sdc], xy, t, config.align_window)

    # The aligned log future in the frame of the aligned log pose.
    origin, yaw_k = log_xy[k], log.yaw[sdc, k]
    fut = future(log, k, horizon)
    f_xy = geometry.to_frame(fut["xy"][sdc], origin, yaw_k)
    f_yaw = geometry.wrap_angle(fut["yaw"][sdc] - yaw_k)
    f_vel = geometry.rotate(fut["vel"][sdc], -yaw_k)
    f_valid = fut["valid"][sdc]
    log_future = jnp.concatenate([f_xy, f_yaw[:, None], f_vel], -1)
    pose = jnp.concatenate(
        [geometry.to_frame(xy, origin, yaw_k), geometry.wrap_angle(yaw - yaw_k)[None]]
    )
    log_speed = jnp.hypot(log.vel_x[sdc, k], log.vel_y[sdc, k])
    blended = augment.blend_to_log(
        log_future, f_valid, log_speed, pose, speed, config.blend_horizon
    )
    # Back to the global frame.
    g_xy = geometry.rotate(blended[:, :2], yaw_k) + origin
    g_yaw = geometry.wrap_angle(blended[:, 2] + yaw_k)
    g_vel = geometry.rotate(blended[:, 3:5], yaw_k)

    # Every object's "log" is its simulated trajectory; the SDC's future after
    # t is the relabelled one (steps past the end of the arrays are dropped).
    steps = jnp.arange(num_t)
    rel = steps - (t + 1)
    in_future = (rel >= 0) & (rel < horizon)
    j = jnp.clip(rel, 0, horizon - 1)
    is_sdc = (jnp.arange(log.num_objects) == sdc)[:, None]

    def field(sim_value, sdc_future, fill):
        sdc_row = jnp.where(in_future, sdc_future[j], fill)
        sdc_row = jnp.where(steps <= t, sim_value[sdc], sdc_row)
        return jnp.where(is_sdc, sdc_row[None], sim_value)

    new_log = sim.replace(
        x=field(sim.x, g_xy[:, 0], 0.0),
        y=field(sim.y, g_xy[:, 1], 0.0),
        yaw=field(sim.yaw, g_yaw, -1.0),
        vel_x=field(sim.vel_x, g_vel[:, 0], 0.0),
        vel_y=field(sim.vel_y, g_vel[:, 1], 0.0),
        valid=field(sim.valid, f_valid, False),
    )
    offset = jnp.linalg.norm(xy - origin)
    heading_error = jnp.abs(geometry.wrap_angle(yaw - yaw_k))
    # Steps past the end of the state's arrays are not in the sample.
    future_steps = (f_valid & (t + 1 + jnp.arange(horizon) < num_t)).sum()
    keep = (
        sim.valid[sdc, t]
        & log.valid[sdc, k]
        & (offset <= config.max_offset_m)
        & (heading_error <= config.max_heading_rad)
        & (future_steps >= config.min_future_steps)
    )
    out = state.replace(log_trajectory=new_log, timestep=t)
    info = {
        "keep": keep,
        "aligned_step": k,
        "offset_m": offset,
        "heading_error": heading_error,
        "future_steps": future_steps,
    }
    return out, info


def relabel_many(
    final_states: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: ExperimentConfig,
    relabel_config: RelabelConfig = RelabelConfig(),
) -> tuple[types.Batch, dict[str, jax.Array]]:
    """Samples `(B, S)` of rolled-out states `(B,)` at the relabelled steps
    (jittable).

    Args:
      final_states: `(B, ...)` rolled-out states (`RolloutOutput.final_state`).
      reference_lines: `(B, ...)` each scene's reference lines.
      config: the experiment config (feature sizes, `model.num_future`).
      relabel_config: the relabelling settings.

    Returns:
      `(batch, info)`: a `types.Batch` with leading `(B, S)` and `relabel`'s
      info with leading `(B, S)`.
    """
    steps = jnp.asarray(relabel_config.steps, jnp.int32)
    horizon = config.features.num_future

    def one(state, lines, t):
        st, info = relabel(state, t, horizon, relabel_config)
        return _features.build_batch_item(st, lines, config.features), info

    per_scene = jax.vmap(one, in_axes=(None, None, 0))
    return jax.vmap(per_scene, in_axes=(0, 0, None))(
        final_states, reference_lines, steps
    )


@functools.lru_cache(maxsize=8)
def _programs(config: ExperimentConfig, agents: str, relabel_config: RelabelConfig):
    """The jitted rollout (the evaluation's: `carplan_actor` in
    `waymax_lite.rollout`) and relabelling of a config, compiled once per
    process and reused by every later round."""
    from carplan_jax.evaluation import closed_loop  # noqa: PLC0415
    from waymax_lite import rollout  # noqa: PLC0415

    actor = closed_loop.carplan_actor(config)
    run = rollout.make_batched_rollout(
        actor, rollout.RolloutConfig(agents=agents), params_in_axes=(None, 0)
    )
    label = jax.jit(lambda s, r: relabel_many(s, r, config, relabel_config))
    return run, label


def visited_samples(
    params: Any,
    config: ExperimentConfig,
    scenarios: Sequence[datatypes.SimulatorState],
    *,
    agents: str = "idm",
    relabel_config: RelabelConfig = RelabelConfig(),
    batch_size: int = 16,
    seed: int = 0,
) -> tuple[types.Batch, dict[str, np.ndarray]]:
    """Rolls the policy out on `scenarios` and returns the kept relabelled samples.

    Args:
      params: policy params (as `evaluation.carplan_actor` takes them).
      config: the experiment config.
      scenarios: unbatched scenes (never `synthetic-dev`, `-val` or `-test`).
      agents: the rollout's sim agents (`idm` reactive, `log` replay).
      relabel_config: the relabelling settings.
      batch_size: scenes per rollout call.
      seed: the rollouts' keys (`fold_in(key(seed), scene index)`).

    Returns:
      `(batch, stats)`: the kept samples as a numpy `types.Batch` `(N, ...)`,
      and per visited state `(scenes * S,)` arrays `keep`, `offset_m`,
      `heading_error`, `aligned_step`, `visited_step`, `scene`; per scene
      `(scenes,)` the rollout's episode results `episode/<key>`
      (`waymax_lite.evaluation.episode_results`: OR, CR, AR, ... as the
      evaluation scores them).
    """
    from carplan_jax.evaluation import closed_loop  # noqa: PLC0415

    run, label = _programs(config, agents, relabel_config)
    base = jax.random.key(seed)
    kept, stats, episodes = [], [], []
    for lo in range(0, len(scenarios), batch_size):
        chunk = list(scenarios[lo : lo + batch_size])
        n = len(chunk)
        chunk += [chunk[-1]] * (batch_size - n)
        inputs = [closed_loop.scenario_inputs(s, config) for s in chunk]
        stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *xs)  # noqa: E731
        states, scene_inputs = stack(chunk), stack(inputs)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(
            jnp.arange(lo, lo + batch_size)
        )
        out = run((params, scene_inputs), states, keys)
        m = jax.tree.map(lambda x, n=n: np.asarray(x)[:n], out.metrics)
        episodes.append(
            evaluation.episode_results(m.overlap, m.offroad, m.progress, m.valid)
        )
        batch, info = jax.device_get(
            label(out.final_state, scene_inputs.reference_lines)
        )
        info = {k: np.asarray(v)[:n] for k, v in info.items()}
        info["visited_step"] = np.broadcast_to(
            np.asarray(relabel_config.steps), info["keep"].shape
        )
        info["scene"] = np.broadcast_to(
            np.arange(lo, lo + n)[:, None], info["keep"].shape
        )
        keep = info["keep"]
        kept.append(
            jax.tree.map(lambda x, keep=keep, n=n: np.asarray(x)[:n][keep], batch)
        )
        stats.append({k: v.reshape(-1) for k, v in info.items()})
    samples = jax.tree.map(lambda *xs: np.concatenate(xs), *kept)
    out = {k: np.concatenate([s[k] for s in stats]) for k in stats[0]}
    for key in episodes[0]:
        out[f"episode/{key}"] = np.concatenate([np.asarray(e[key]) for e in episodes])
    return samples, out
