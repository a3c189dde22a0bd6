"""Training targets from the logged future, and whole training samples (jittable).

`build_targets` adds, at the state's step, the logged future of the AV and the
agents in the AV frame, the target reference line and the road edges near the
logged path (for the drivable-area loss); `build_batch_item` is features +
targets of one scenario.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import types
from carplan_jax.config import FeatureConfig
from carplan_jax.features import distances
from carplan_jax.features.build import av_pose, build_features, future
from carplan_jax.features.map_pieces import MapPolylines
from waymax_lite import datatypes, geometry


def build_targets(
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: FeatureConfig,
    *,
    t: jax.Array | int | None = None,
    map_polylines: MapPolylines | None = None,
    features: types.Features | None = None,
) -> types.Targets:
    """Training targets at step `t` from the logged future (jittable, unbatched).

    Args:
      state, reference_lines, config, t, map_polylines: as `build_features`.
      features: `build_features(...)` of the same arguments (recomputed if None);
        the agent, map and reference-line slots of the targets follow it.

    Returns:
      `types.Targets` in the AV frame at `t`.
    """
    state = jax.tree.map(jnp.asarray, state)
    t = state.timestep if t is None else jnp.asarray(t, jnp.int32)
    if features is None:
        features = build_features(
            state, reference_lines, config, t=t, map_polylines=map_polylines
        )
    num_t = config.num_future
    log = state.log_trajectory
    sdc = state.object_metadata.sdc_index
    origin, yaw0 = av_pose(state.sim_trajectory, sdc, t)
    fut = future(log, t, num_t)

    def to_local(i):
        xy = geometry.to_frame(fut["xy"][i], origin, yaw0)
        yaw = geometry.wrap_angle(fut["yaw"][i] - yaw0)
        vel = geometry.rotate(fut["vel"][i], -yaw0)
        out = jnp.concatenate([xy, yaw[..., None], vel], -1)
        valid = fut["valid"][i]
        return jnp.where(valid[..., None], out, 0.0), valid

    av_future, av_valid = to_local(sdc)
    idx = features.agent_index
    ag_future, ag_valid = to_local(jnp.clip(idx, 0, log.num_objects - 1))
    ag_valid = ag_valid & (idx >= 0)[:, None]
    ag_future = jnp.where(ag_valid[..., None], ag_future, 0.0)

    disp_agent = ag_future[..., :2] - av_future[None, :, :2]
    disp_agent_valid = ag_valid & av_valid[None]
    disp_map = features.map_center[:, None, :2] - av_future[None, :, :2]
    disp_map_valid = features.map_mask[:, None] & av_valid[None]

    edges = _road_edges_near_path(
        state,
        av_xy=jnp.concatenate([jnp.zeros((1, 2)), av_future[:, :2]], 0),
        av_valid=jnp.concatenate([jnp.ones((1,), bool), av_valid]),
        origin=origin,
        yaw=yaw0,
        config=config,
    )
    return types.Targets(
        av_future=av_future,
        av_future_valid=av_valid,
        agent_future=ag_future,
        agent_future_valid=ag_valid,
        disp_agent=jnp.where(disp_agent_valid[..., None], disp_agent, 0.0),
        disp_agent_valid=disp_agent_valid,
        disp_map=jnp.where(disp_map_valid[..., None], disp_map, 0.0),
        disp_map_valid=disp_map_valid,
        ref_projection=ref_projection(features, av_future, av_valid, config),
        **edges,
    )


def ref_projection(
    features: types.Features,
    av_future: jax.Array,
    av_future_valid: jax.Array,
    config: FeatureConfig,
) -> jax.Array:
    """`(R, 2)` (s, d) of the last valid AV future point on each reference line.

    s = arc length along the line of its nearest point, d = the distance to it;
    `distances.BIG` for invalid lines or without a valid future (PLUTO's target rule).
    """
    num_t = av_future.shape[-2]
    last = jnp.max(jnp.where(av_future_valid, jnp.arange(num_t), -1))
    goal = av_future[jnp.maximum(last, 0), :2]
    d2 = jnp.where(
        features.ref_valid, jnp.sum((features.ref_pos - goal) ** 2, -1), distances.BIG
    )
    j = jnp.argmin(d2, -1)
    s = j.astype(jnp.float32) * config.ref_spacing
    d = jnp.sqrt(jnp.min(d2, -1))
    ok = features.ref_mask & (last >= 0)
    return jnp.where(ok[:, None], jnp.stack([s, d], -1), distances.BIG)


def _road_edges_near_path(
    state: datatypes.SimulatorState,
    *,
    av_xy: jax.Array,
    av_valid: jax.Array,
    origin: jax.Array,
    yaw: jax.Array,
    config: FeatureConfig,
) -> dict[str, jax.Array]:
    """The `num_edge_points` road-edge samples nearest the AV's logged path.

    The drivable-area loss (`training.drivable`) measures plans against them,
    with the offroad metric's side rule: the edge direction and, at a polyline's
    corner, the previous sample's direction (`edge_dir_prev`, 0 when the previous
    array entry belongs to another polyline). A polyline's last sample takes the
    direction of its last segment (the metric gives it none).

    Args:
      state: the unbatched state.
      av_xy: `(T', 2)` AV-frame path points (current + future); `av_valid (T',)`.
      origin, yaw: the AV pose (global).
      config: feature caps.

    Returns:
      Targets fields `edge_xy`, `edge_dir`, `edge_dir_prev` `(E, 2)` (AV frame)
      and `edge_valid (E,)`.
    """
    rg = state.roadgraph_points
    is_edge = rg.valid & ((rg.types == 15) | (rg.types == 16))
    xy = geometry.to_frame(rg.xy, origin, yaw)  # (Rg, 2)
    path, path_ok = av_xy[::4], av_valid[::4]  # (T'/4, 2)
    num_e = config.num_edge_points
    d2 = distances.exact_where_ranked(
        jnp.where(
            is_edge, distances.min_sq_dist_fast(xy, path, path_ok), distances.BIG
        ),
        num_e,
        lambda i: distances.min_sq_dist_exact(xy[i], path, path_ok),
    )
    if d2.shape[0] < num_e:
        d2 = jnp.concatenate([d2, jnp.full((num_e - d2.shape[0],), distances.BIG)])
    _, sel = jax.lax.top_k(-d2, num_e)
    sel = jnp.sort(sel)  # roadgraph order: independent of distance ties
    ok = d2[sel] < distances.BIG
    sel = jnp.clip(sel, 0, rg.num_points - 1)
    prev = jnp.maximum(sel - 1, 0)
    same = (rg.ids[prev] == rg.ids[sel]) & (sel > 0)
    dirs = geometry.rotate(rg.dir_xy, -yaw)
    m = ok[:, None]
    d_prev = jnp.where(m & same[:, None], dirs[prev], 0.0)
    # A polyline's last sample has no direction (the metric scores it 0 = on the
    # edge, which as a cost would charge a full circle radius on either side):
    # use the previous segment's.
    d_sel = dirs[sel]
    d_sel = jnp.where(jnp.sum(d_sel**2, -1, keepdims=True) > 1e-12, d_sel, d_prev)
    return {
        "edge_xy": jnp.where(m, xy[sel], 0.0),
        "edge_dir": jnp.where(m, d_sel, 0.0),
        "edge_dir_prev": d_prev,
        "edge_valid": ok,
    }


def build_batch_item(
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: FeatureConfig,
    *,
    t: jax.Array | int | None = None,
) -> types.Batch:
    """Features and targets of one state (unbatched `types.Batch`)."""
    feats = build_features(state, reference_lines, config, t=t)
    return types.Batch(
        features=feats,
        targets=build_targets(state, reference_lines, config, t=t, features=feats),
    )


def dummy_targets(config: FeatureConfig) -> types.Targets:
    """All-invalid targets of the configured shapes (numpy)."""
    t, na, m = config.num_future, config.num_agents, config.num_polylines
    r, e = config.num_ref_lines, config.num_edge_points
    z = np.zeros
    return types.Targets(
        av_future=z((t, 5), np.float32),
        av_future_valid=z((t,), bool),
        agent_future=z((na, t, 5), np.float32),
        agent_future_valid=z((na, t), bool),
        disp_agent=z((na, t, 2), np.float32),
        disp_agent_valid=z((na, t), bool),
        disp_map=z((m, t, 2), np.float32),
        disp_map_valid=z((m, t), bool),
        ref_projection=z((r, 2), np.float32),
        edge_xy=z((e, 2), np.float32),
        edge_dir=z((e, 2), np.float32),
        edge_dir_prev=z((e, 2), np.float32),
        edge_valid=z((e,), bool),
    )
