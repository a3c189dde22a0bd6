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


def raise_first_bad(
    bad: np.ndarray,
    values: np.ndarray,
    reason: str,
    path,
    record,
    field: str,
    axes: tuple[str, ...] = (),
) -> None:
    """Raises `DataError` naming the first True entry of `bad`, if any.

    Args:
      bad: boolean mask, same shape as `values`.
      values: the decoded values (the bad one is quoted).
      reason: e.g. "NaN or inf in a valid slot".
      field: the record's field (tf.Example key or Scenario field path).
      axes: names of the axes of `bad` (e.g. ("object", "step")), for the message;
        the flat index into the field's list is always given.
    """
    bad = np.asarray(bad, bool)
    if not bad.any():
        return
    pos = tuple(int(i) for i in np.argwhere(bad)[0])
    flat = int(np.ravel_multi_index(pos, bad.shape)) if bad.ndim else 0
    named = ", ".join(f"{a} {p}" for a, p in zip(axes, pos, strict=False))
    at = f"{named} (index {flat})" if named else f"index {flat}"
    value = np.asarray(values)[pos] if bad.ndim else np.asarray(values)
    raise DataError(
        f"{reason}: {value.item()!r} at {at}; {int(bad.sum())} bad value(s)",
        path,
        record,
        field,
    )


def check_finite(values, valid, path, record, field, axes=()) -> None:
    """`DataError` if a valid entry of `values` is NaN or inf."""
    values = np.asarray(values)
    bad = ~np.isfinite(values) & np.broadcast_to(valid, values.shape)
    raise_first_bad(
        bad, values, "NaN or inf in a valid slot", path, record, field, axes
    )


def check_positive(values, valid, path, record, field, axes=()) -> None:
    """`DataError` if a valid entry of `values` is <= 0 (object sizes)."""
    values = np.asarray(values)
    bad = ~(values > 0) & np.broadcast_to(valid, values.shape)
    raise_first_bad(
        bad, values, "non-positive size at a valid step", path, record, field, axes
    )


def check_in(values, allowed, valid, path, record, field, what, axes=()) -> None:
    """`DataError` if a valid entry of `values` is not one of `allowed`."""
    values = np.asarray(values)
    ok = np.isin(values, np.asarray(list(allowed)))
    bad = ~ok & np.broadcast_to(valid, values.shape)
    raise_first_bad(
        bad, values, f"{what} outside the WOMD enum", path, record, field, axes
    )


# WOMD enums.
OBJECT_TYPES = (0, 1, 2, 3, 4)
ROADGRAPH_TYPES = (0, 1, 2, 3, *range(5, 21))
LIGHT_STATES = tuple(range(9))


def wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Wraps angles to [-pi, pi): `(yaw + pi) mod 2 pi - pi` in float32.

    Computed in float32 as Waymax's loader does, so the loaded yaws are Waymax's
    to the bit (in float64, about one logged yaw in ten differs by an ulp or two,
    which sim agents that copy log yaws carry into every step).
    """
    pi = np.float32(np.pi)
    y = np.mod(np.asarray(yaw, np.float32) + pi, np.float32(2 * np.pi)) - pi
    # float32(pi) > pi: a value just below pi can round up onto it.
    return np.where(y >= np.float32(np.pi), np.float32(-np.pi), y)


def masked_size(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Masked mean over time `(A, T) -> (A, T)` broadcast; -1 if never valid."""
    v = np.asarray(values, np.float64)
    n = valid.sum(-1, keepdims=True)
    mean = np.where(valid, v, 0.0).sum(-1, keepdims=True) / np.maximum(n, 1)
    mean = np.where(n > 0, mean, -1.0)
    return np.broadcast_to(mean, v.shape).astype(np.float32)


def closest_approach(xy: np.ndarray, valid: np.ndarray, sdc: int) -> np.ndarray:
    """`(N,)` min over steps where both are valid of the distance to the SDC [m].

    Args:
      xy: `(N, T, 2)` positions.
      valid: `(N, T)` bool.
      sdc: the SDC's row.

    Returns:
      `(N,)` float64, inf for a track never valid together with the SDC.
    """
    xy = np.asarray(xy, np.float64)
    both = valid & valid[sdc][None, :]
    d = np.linalg.norm(xy - xy[sdc][None], axis=-1)
    return np.where(both, d, np.inf).min(-1, initial=np.inf)


def select_objects(
    capacity: int,
    exists: np.ndarray,
    is_sdc: np.ndarray,
    priority: np.ndarray,
    xy: np.ndarray,
    valid: np.ndarray,
    now: int,
    path=None,
    record=None,
) -> np.ndarray:
    """Slot indices to keep, in their original order, at most `capacity` of them.

    If more tracks exist than `capacity`, keeps, in this order: the SDC; the
    `priority` tracks (tracks to predict, objects of interest); every track
    valid at step `now`, nearest to the SDC at that step first; then the others
    by their closest approach to the SDC over the whole scenario
    (`closest_approach`). So no object on the road now is dropped while fewer
    than `capacity` are valid now. Ties keep the slot order. Warns once with how
    many tracks were dropped and how many of those are valid now.

    Args:
      capacity: max number of objects A.
      exists: `(N,)` bool, a real track occupies the slot.
      is_sdc: `(N,)` bool.
      priority: `(N,)` bool.
      xy: `(N, T, 2)` logged positions.
      valid: `(N, T)` bool logged validity.
      now: the current step.
    """
    idx = np.nonzero(exists)[0]
    if len(idx) <= capacity:
        return idx
    sdc = int(np.argmax(is_sdc))
    now_valid = valid[:, now]
    xy64 = np.asarray(xy, np.float64)
    d_now = np.linalg.norm(xy64[:, now] - xy64[sdc, now][None], axis=-1)
    dist = np.where(now_valid, d_now, closest_approach(xy, valid, sdc))
    klass = np.where(is_sdc, 0, np.where(priority, 1, np.where(now_valid, 2, 3)))
    order = np.lexsort((idx, dist[idx], klass[idx]))
    keep = np.sort(idx[order[:capacity]])
    dropped = idx[order[capacity:]]
    n_now = int(valid[dropped, now].sum())
    warnings.warn(
        f"{where_located(path, record)}: objects: dropped {len(dropped)} tracks, "
        f"{n_now} of them valid at the current step (kept {capacity}, capacity)",
        TruncationWarning,
        stacklevel=3,
    )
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
    timestamp_micros; invalid entries become -1 (floats and ints), except the
    sizes, which are the masked mean over valid steps at every step (-1 only for
    an object that is never valid).
    """
    valid = np.asarray(valid, bool)
    out = {}
    for name in ("x", "y", "z", "vel_x", "vel_y"):
        out[name] = np.where(valid, fields[name], -1.0).astype(np.float32)
    out["yaw"] = np.where(valid, wrap_yaw(fields["yaw"]), np.float32(-1.0))
    # Sizes at every step, invalid ones included (Waymax's loader): an object
    # injected after the warm-up must carry its real box, not -1 x -1.
    for name in ("length", "width", "height"):
        out[name] = masked_size(fields[name], valid)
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
