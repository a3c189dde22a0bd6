"""Host-side (numpy) helpers shared by the tf.Example and Scenario readers."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from waymax_lite import datatypes as dt
from waymax_lite.io.errors import DataError


class TruncationWarning(UserWarning):
    """Valid data (objects, roadgraph samples, lights, paths) was cut to capacity.

    Turn it into an error with ``warnings.simplefilter("error", TruncationWarning)``.
    """


def where_located(path, record) -> str:
    loc = "<bytes>" if path is None else str(path)
    return loc if record is None else f"{loc}: record {record}"


def warn_truncation(what: str, dropped: int, kept: int, path, record) -> None:
    """Emits one `TruncationWarning` saying how many valid items were cut."""
    warnings.warn(
        f"{where_located(path, record)}: {what}: dropped {dropped} valid, kept "
        f"{kept} (capacity)",
        TruncationWarning,
        stacklevel=3,
    )


def wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Wraps angles to [-pi, pi) as float32 (computed in float64)."""
    y = np.mod(np.asarray(yaw, np.float64) + np.pi, 2 * np.pi) - np.pi
    y = y.astype(np.float32)
    # float32(pi) > pi: a value just below pi can round up onto it.
    return np.where(y >= np.float32(np.pi), np.float32(-np.pi), y)


def masked_size(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Masked mean over time `(A, T) -> (A, T)` broadcast; -1 if never valid."""
    v = np.asarray(values, np.float64)
    n = valid.sum(-1, keepdims=True)
    mean = np.where(valid, v, 0.0).sum(-1, keepdims=True) / np.maximum(n, 1)
    mean = np.where(n > 0, mean, -1.0)
    return np.broadcast_to(mean, v.shape).astype(np.float32)


def select_objects(
    capacity: int,
    exists: np.ndarray,
    is_sdc: np.ndarray,
    priority: np.ndarray,
    xy_now: np.ndarray,
    valid_now: np.ndarray,
    path=None,
    record=None,
) -> np.ndarray:
    """Slot indices to keep, in their original order, at most `capacity` of them.

    If more slots exist than `capacity`, keeps the SDC, then `priority` slots
    (tracks to predict, objects of interest), then the nearest to the SDC at the
    current step (objects invalid now last), and warns once with the count dropped.

    Args:
      capacity: max number of objects A.
      exists: `(N,)` bool, a real track occupies the slot.
      is_sdc: `(N,)` bool.
      priority: `(N,)` bool.
      xy_now: `(N, 2)` positions at the current step.
      valid_now: `(N,)` bool validity at the current step.
    """
    idx = np.nonzero(exists)[0]
    if len(idx) <= capacity:
        return idx
    sdc = int(np.argmax(is_sdc))
    dist = np.linalg.norm(xy_now - xy_now[sdc], axis=-1)
    if not valid_now[sdc]:
        dist = np.zeros_like(dist)
    dist = np.where(valid_now, dist, np.inf)
    klass = np.where(is_sdc, 0, np.where(priority, 1, 2))
    order = np.lexsort((idx, dist[idx], klass[idx]))
    keep = np.sort(idx[order[:capacity]])
    warn_truncation("objects", len(idx) - capacity, capacity, path, record)
    return keep


def fit(a: np.ndarray, n: int, fill, axis: int = 0) -> np.ndarray:
    """Cuts or pads `a` along `axis` to length `n` with `fill`."""
    a = np.asarray(a)
    size = a.shape[axis]
    if size >= n:
        return np.take(a, np.arange(n), axis=axis)
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, n - size)
    return np.pad(a, pad, constant_values=fill)


def build_trajectory(fields: dict[str, np.ndarray], valid: np.ndarray) -> dt.Trajectory:
    """`Trajectory` from `(A, T)` arrays; wraps yaw, broadcasts sizes, fills -1.

    `fields` holds x, y, z, vel_x, vel_y, yaw, length, width, height and
    timestamp_micros; invalid entries become -1 (floats and ints).
    """
    valid = np.asarray(valid, bool)
    out = {}
    for name in ("x", "y", "z", "vel_x", "vel_y"):
        out[name] = np.where(valid, fields[name], -1.0).astype(np.float32)
    out["yaw"] = np.where(valid, wrap_yaw(fields["yaw"]), np.float32(-1.0))
    for name in ("length", "width", "height"):
        out[name] = np.where(valid, masked_size(fields[name], valid), -1.0).astype(
            np.float32
        )
    ts = np.asarray(fields["timestamp_micros"], np.int64)
    out["timestamp_micros"] = np.where(valid, ts, -1).astype(np.int32)
    return dt.Trajectory(valid=valid, **out)


def _cpu():
    return jax.devices("cpu")[0]


def assemble_state(
    log_trajectory: dt.Trajectory,
    object_metadata: dt.ObjectMetadata,
    roadgraph_points: dt.RoadgraphPoints,
    log_traffic_light: dt.TrafficLights,
    sdc_paths: dt.Paths,
    scenario_id: str,
    timestep: int,
    path=None,
    record=None,
) -> dt.SimulatorState:
    """`datatypes.make_simulator_state` on the host CPU; leaves as numpy arrays."""
    try:
        sid = dt.encode_scenario_id(scenario_id)
    except (ValueError, UnicodeEncodeError) as e:
        raise DataError(str(e), path, record, "scenario_id") from None
    with jax.default_device(_cpu()):
        state = dt.make_simulator_state(
            log_trajectory,
            object_metadata,
            roadgraph_points,
            log_traffic_light,
            sdc_paths=sdc_paths,
            scenario_id=sid,
            timestep=timestep,
        )
    return jax.tree.map(np.asarray, state)


def empty_paths(p: int, q: int) -> dt.Paths:
    """All-invalid `Paths` of shape `(p, q)` as numpy arrays."""
    shape = (p, q)
    return dt.Paths(
        x=np.full(shape, -1.0, np.float32),
        y=np.full(shape, -1.0, np.float32),
        z=np.full(shape, -1.0, np.float32),
        ids=np.full(shape, -1, np.int32),
        valid=np.zeros(shape, bool),
        arc_length=np.full(shape, -1.0, np.float32),
        on_route=np.zeros((p, 1), bool),
    )
