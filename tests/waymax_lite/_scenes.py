"""Small hand-built scenes for rollout tests (straight two-way road)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from waymax_lite import datatypes

T = datatypes.NUM_TIMESTEPS


def straight_road_scene(
    speeds=(10.0, 6.0, 8.0),
    starts=(0.0, 35.0, -30.0),
    lanes=(0.0, 3.5, 3.5),
    num_objects=6,
    scenario_id="straight",
    length=300.0,
    sdc_decel=0.0,
) -> datatypes.SimulatorState:
    """Objects driving along +x at constant speed; SDC is object 0.

    With `sdc_decel > 0` the SDC's log brakes at that rate from t = 1 s to a stop.

    Road edges at y = -2 (direction +x) and y = +6 (direction -x), so the band
    -2 < y < 6 is on-road (drivable side to the left of each edge direction).
    Unused slots are padding.
    """
    t = np.arange(T) * datatypes.DT
    x = np.full((num_objects, T), -1.0, np.float32)
    y = np.full((num_objects, T), -1.0, np.float32)
    vx = np.full((num_objects, T), -1.0, np.float32)
    valid = np.zeros((num_objects, T), bool)
    for i, (v, x0, lane) in enumerate(zip(speeds, starts, lanes, strict=True)):
        if i == 0 and sdc_decel > 0:
            tb = np.clip(t - 1.0, 0.0, v / sdc_decel)
            vel = np.where(t < 1.0, v, np.maximum(v - sdc_decel * (t - 1.0), 0.0))
            x[i] = x0 + v * np.minimum(t, 1.0) + v * tb - 0.5 * sdc_decel * tb**2
            vx[i] = vel
        else:
            x[i] = x0 + v * t
            vx[i] = v
        y[i] = lane
        valid[i] = True
    zeros = np.where(valid, 0.0, -1.0).astype(np.float32)
    size = np.where(valid, 1.0, -1.0).astype(np.float32)
    traj = datatypes.Trajectory(
        x=jnp.asarray(x),
        y=jnp.asarray(y),
        z=jnp.asarray(zeros),
        vel_x=jnp.asarray(vx),
        vel_y=jnp.asarray(zeros),
        yaw=jnp.asarray(zeros),
        valid=jnp.asarray(valid),
        timestamp_micros=jnp.asarray(
            np.broadcast_to(np.arange(T) * 100_000, (num_objects, T)), jnp.int32
        ),
        length=jnp.asarray(size * 4.5),
        width=jnp.asarray(size * 2.0),
        height=jnp.asarray(size * 1.5),
    )
    n_real = len(speeds)
    meta = datatypes.ObjectMetadata(
        ids=jnp.asarray(
            np.where(np.arange(num_objects) < n_real, np.arange(num_objects), -1),
            jnp.int32,
        ),
        object_types=jnp.asarray((np.arange(num_objects) < n_real).astype(np.int32)),
        is_sdc=jnp.arange(num_objects) == 0,
        is_modeled=jnp.zeros(num_objects, bool),
        is_valid=jnp.arange(num_objects) < n_real,
        objects_of_interest=jnp.zeros(num_objects, bool),
        is_controlled=jnp.zeros(num_objects, bool),
    )
    xs = np.arange(-50.0, length, 1.0, dtype=np.float32)
    n = len(xs)
    px = np.concatenate([xs, xs[::-1]])
    py = np.concatenate([np.full(n, -2.0), np.full(n, 6.0)]).astype(np.float32)
    dx = np.concatenate([np.ones(n), -np.ones(n)]).astype(np.float32)
    dx[n - 1] = 0.0
    dx[-1] = 0.0
    zeros_r = np.zeros(2 * n, np.float32)
    rg = datatypes.RoadgraphPoints(
        x=jnp.asarray(px),
        y=jnp.asarray(py),
        z=jnp.asarray(zeros_r),
        dir_x=jnp.asarray(dx),
        dir_y=jnp.asarray(zeros_r),
        dir_z=jnp.asarray(zeros_r),
        types=jnp.full(2 * n, 15, jnp.int32),
        ids=jnp.asarray(np.r_[np.ones(n), 2 * np.ones(n)], jnp.int32),
        valid=jnp.ones(2 * n, bool),
    )
    return datatypes.make_simulator_state(
        traj, meta, rg, datatypes.TrafficLights.empty(2), scenario_id=scenario_id
    )
