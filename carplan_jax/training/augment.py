"""State-perturbation augmentation (PLUTO / PlanTF), applied inside the train step.

Training samples show the AV exactly on its logged state, so a policy never
learns to come back once closed-loop drift puts it beside its line. With
probability `augment.perturb_prob` a sample's AV current state is perturbed,
uniformly within the configured bounds (PLUTO's: +-1.0 m along, +-0.75 m across,
+-0.35 rad, +-1 m/s, +-0.5 m/s^2, +-0.1 rad/s), the whole sample is
re-expressed in the perturbed AV frame, and the target is re-fitted so that it
returns smoothly to the logged future:

  p(tau) = L(tau) + h00(s) d0 + h10(s) H d0',   s = min(tau / H, 1),

a cubic Hermite blend (h00 = 2s^3 - 3s^2 + 1, h10 = s^3 - 2s^2 + s) of the
offset d0 between the perturbed and the logged pose and of the velocity
difference d0', over the blend horizon H: it starts at the perturbed position
with the perturbed velocity, is C1, and equals the log from tau = H on.
Velocities are its derivative, headings follow the velocity direction.

Everything here works on the AV-frame sample (features + targets), so it is a
pure jittable function of (sample, key) and every epoch sees new perturbations;
map pieces and agents are not re-selected for the new pose (they were chosen
within 1 m of it). Slow samples (speed below `min_speed`) are not perturbed:
a car waiting at a stop line cannot drive sideways back to its lane.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from carplan_jax import features as _features
from carplan_jax import types
from carplan_jax.config import ExperimentConfig
from waymax_lite import datatypes, geometry


def _hermite(s: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """h00, h10 and their derivatives d/ds at s in [0, 1]."""
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    return h00, h10, 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1


def blend_to_log(
    log_future: jax.Array,
    log_valid: jax.Array,
    speed: jax.Array,
    pose: jax.Array,
    new_speed: jax.Array,
    horizon: float,
) -> jax.Array:
    """Re-fits a logged AV future so that it starts at a perturbed state.

    Args:
      log_future: `(T, 5)` (x, y, yaw, vx, vy) logged future in the ORIGINAL AV
        frame (the logged current pose is the origin, heading +x).
      log_valid: `(T,)` bool.
      speed: `()` logged current speed [m/s] (along +x).
      pose: `(3,)` perturbed current pose (x, y, yaw) in the original frame.
      new_speed: `()` perturbed current speed [m/s] (along the new heading).
      horizon: blend horizon H [s].

    Returns:
      `(T, 5)` the blended future, still in the original frame (invalid steps 0).
    """
    num_t = log_future.shape[0]
    tau = datatypes.DT * jnp.arange(1, num_t + 1, dtype=jnp.float32)
    s = jnp.clip(tau / horizon, 0.0, 1.0)
    h00, h10, dh00, dh10 = _hermite(s)
    inside = (s < 1.0)[:, None]
    d0 = pose[:2]
    v_new = new_speed * jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    dv0 = v_new - jnp.stack([speed, 0.0])
    delta = h00[:, None] * d0 + (h10 * horizon)[:, None] * dv0
    ddelta = (dh00 / horizon)[:, None] * d0 + dh10[:, None] * dv0
    delta = jnp.where(inside, delta, 0.0)
    ddelta = jnp.where(inside, ddelta, 0.0)
    xy = log_future[:, :2] + delta
    vel = log_future[:, 3:5] + ddelta
    log_speed = jnp.linalg.norm(log_future[:, 3:5], axis=-1)
    moving = (log_speed > 1.0) & (jnp.linalg.norm(vel, axis=-1) > 1.0)
    turn = geometry.wrap_angle(
        jnp.arctan2(vel[:, 1], vel[:, 0])
        - jnp.arctan2(log_future[:, 4], log_future[:, 3])
    )
    turn = jnp.where(moving, turn, pose[2] * jnp.where(inside[:, 0], h00, 0.0))
    yaw = geometry.wrap_angle(log_future[:, 2] + turn)
    out = jnp.concatenate([xy, yaw[:, None], vel], -1)
    return jnp.where(log_valid[:, None], out, 0.0)


def _to_new_frame(pose: jax.Array):
    origin, yaw = pose[:2], pose[2]
    pts = lambda p: geometry.to_frame(p, origin, yaw)
    vecs = lambda v: geometry.rotate(v, -yaw)
    heads = lambda h: geometry.wrap_angle(h - yaw)
    return pts, vecs, heads


def _traj5(traj: jax.Array, valid: jax.Array, pose: jax.Array) -> jax.Array:
    pts, vecs, heads = _to_new_frame(pose)
    out = jnp.concatenate(
        [pts(traj[..., :2]), heads(traj[..., 2])[..., None], vecs(traj[..., 3:5])], -1
    )
    return jnp.where(valid[..., None], out, 0.0)


def apply_perturbation(
    sample: types.Batch,
    pose: jax.Array,
    dv: jax.Array,
    da: jax.Array,
    dyr: jax.Array,
    config: ExperimentConfig,
) -> types.Batch:
    """The sample seen from a perturbed AV state (unbatched).

    Args:
      sample: an unbatched `types.Batch` (AV frame at the logged state).
      pose: `(3,)` perturbed AV pose (x, y, yaw) in the sample's frame.
      dv, da, dyr: `()` speed, acceleration and yaw-rate offsets.
      config: the experiment config (`augment.blend_horizon`, feature sizes).

    Returns:
      The re-expressed sample with a target that returns to the log.
    """
    sample = jax.tree.map(jnp.asarray, sample)
    f, tg = sample.features, sample.targets
    pts, vecs, heads = _to_new_frame(pose)
    m = lambda x, valid: jnp.where(valid[..., None], x, 0.0)
    speed = f.av_state[3]
    new_speed = jnp.maximum(speed + dv, 0.0)
    av_state = f.av_state.at[3].set(new_speed)
    av_state = av_state.at[4].add(da).at[5].add(dyr)
    map_center = jnp.concatenate(
        [pts(f.map_center[:, :2]), heads(f.map_center[:, 2:])], -1
    )
    feats = f.replace(
        av_state=av_state,
        agent_pos=m(pts(f.agent_pos), f.agent_valid),
        agent_heading=jnp.where(f.agent_valid, heads(f.agent_heading), 0.0),
        agent_vel=m(vecs(f.agent_vel), f.agent_valid),
        map_pos=m(pts(f.map_pos), f.map_valid),
        map_vec=m(vecs(f.map_vec), f.map_valid),
        map_center=m(map_center, f.map_mask),
        ref_pos=m(pts(f.ref_pos), f.ref_valid),
        ref_vec=m(vecs(f.ref_vec), f.ref_valid),
    )
    blended = blend_to_log(
        tg.av_future,
        tg.av_future_valid,
        speed,
        pose,
        new_speed,
        config.augment.blend_horizon,
    )
    av_future = _traj5(blended, tg.av_future_valid, pose)
    agent_future = _traj5(tg.agent_future, tg.agent_future_valid, pose)
    disp_agent = agent_future[..., :2] - av_future[None, :, :2]
    disp_map = map_center[:, None, :2] - av_future[None, :, :2]
    targets = tg.replace(
        av_future=av_future,
        agent_future=agent_future,
        disp_agent=m(disp_agent, tg.disp_agent_valid),
        disp_map=m(disp_map, tg.disp_map_valid),
        ref_projection=_features.ref_projection(
            feats, av_future, tg.av_future_valid, config.features
        ),
        edge_xy=m(pts(tg.edge_xy), tg.edge_valid),
        edge_dir=m(vecs(tg.edge_dir), tg.edge_valid),
        edge_dir_prev=m(vecs(tg.edge_dir_prev), tg.edge_valid),
    )
    return types.Batch(features=feats, targets=targets)


def perturb_sample(
    sample: types.Batch, key: jax.Array, config: ExperimentConfig
) -> types.Batch:
    """Randomly perturbed sample (unbatched); identical when not drawn.

    With probability `augment.perturb_prob` (and only if the AV moves at least
    `augment.min_speed`), draws (x, y, yaw, v, a, yaw rate) offsets uniformly in
    +-bounds and applies `apply_perturbation`. The sample is returned unchanged,
    bit for bit, when the perturbation is not drawn (so p = 0 is today's sample).
    """
    ac = config.augment
    k_apply, k_u = jax.random.split(key)
    bounds = jnp.asarray(
        [ac.max_x, ac.max_y, ac.max_yaw, ac.max_speed, ac.max_accel, ac.max_yaw_rate],
        jnp.float32,
    )
    u = jax.random.uniform(k_u, (6,), minval=-1.0, maxval=1.0) * bounds
    draw = jax.random.bernoulli(k_apply, ac.perturb_prob)
    draw = draw & (sample.features.av_state[3] >= ac.min_speed)
    draw = draw & sample.targets.av_future_valid.any()
    new = apply_perturbation(sample, u[:3], u[3], u[4], u[5], config)
    return jax.tree.map(lambda a, b: jnp.where(draw, a, b), new, sample)


def perturb_batch(
    batch: types.Batch, key: jax.Array, config: ExperimentConfig
) -> types.Batch:
    """`perturb_sample` over a batch with one leading dim `(B, ...)`."""
    if config.augment.perturb_prob <= 0:
        return batch
    n = batch.features.av_state.shape[0]
    keys = jax.random.split(key, n)
    return jax.vmap(lambda s, k: perturb_sample(s, k, config))(batch, keys)


__all__ = ["apply_perturbation", "blend_to_log", "perturb_batch", "perturb_sample"]
