"""WOMD `tf.train.Example` -> `SimulatorState` without TF.

Every list is checked against its expected length (no silent padding); the
roadgraph size R (20,000 in v1.0/v1.1, 30,000 in v1.2+) and the number of light
slots L are read from the record and then padded/cut to the `DatasetConfig`
capacity, with a `TruncationWarning` when valid entries are cut. Arrays in the
returned state are host numpy arrays.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
from google.protobuf import message as _message

from waymax_lite import datatypes as dt
from waymax_lite.config import DatasetConfig
from waymax_lite.io import _common
from waymax_lite.io.errors import DataError
from waymax_lite.io.protos import example_classes

NUM_PAST, NUM_CURRENT, NUM_FUTURE = 10, 1, 80
_PARTS = (("past", NUM_PAST), ("current", NUM_CURRENT), ("future", NUM_FUTURE))
# tf.Example state key suffix -> Trajectory field.
_STATE_FLOATS = {
    "x": "x",
    "y": "y",
    "z": "z",
    "velocity_x": "vel_x",
    "velocity_y": "vel_y",
    "bbox_yaw": "yaw",
    "length": "length",
    "width": "width",
    "height": "height",
}

FeatureValue = np.ndarray | list


def decode_example(data: bytes, path=None, record=None) -> dict[str, FeatureValue]:
    """Parses a serialized `tf.train.Example` into `{key: values}`.

    Float lists become float32 arrays, int64 lists int64 arrays, bytes lists
    Python lists of bytes. An empty (unset) feature becomes an empty float array.

    Raises:
      DataError: the bytes are not a decodable Example.
    """
    cls = example_classes()["Example"]
    try:
        ex = cls.FromString(bytes(data))
    except _message.DecodeError as e:
        raise DataError(
            f"undecodable tf.Example: {e}", path, record, "Example"
        ) from None
    out: dict[str, FeatureValue] = {}
    for key, feat in ex.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "float_list":
            out[key] = np.array(feat.float_list.value, np.float32)
        elif kind == "int64_list":
            out[key] = np.array(feat.int64_list.value, np.int64)
        elif kind == "bytes_list":
            out[key] = list(feat.bytes_list.value)
        else:
            out[key] = np.zeros((0,), np.float32)
    return out


def encode_example(features: Mapping[str, FeatureValue]) -> bytes:
    """Serializes `{key: values}` as a `tf.train.Example` (for tests and tools).

    Floating arrays become float lists, integer/bool arrays int64 lists, and
    lists of bytes/str bytes lists.
    """
    classes = example_classes()
    ex = classes["Example"]()
    fmap = ex.features.feature
    for key, value in features.items():
        feat = fmap[key]
        if isinstance(value, list | tuple) and (
            not value or isinstance(value[0], bytes | str)
        ):
            feat.bytes_list.value.extend(
                v.encode() if isinstance(v, str) else v for v in value
            )
            continue
        arr = np.asarray(value).ravel()
        if np.issubdtype(arr.dtype, np.floating):
            feat.float_list.value.extend(arr.astype(np.float32).tolist())
        elif np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool:
            feat.int64_list.value.extend(arr.astype(np.int64).tolist())
        else:
            raise TypeError(f"feature {key!r}: unsupported dtype {arr.dtype}")
    return ex.SerializeToString()


class _Reader:
    """Typed, length-checked access to decoded features."""

    def __init__(self, features, path, record):
        self.f, self.path, self.record = features, path, record

    def error(self, key, reason):
        return DataError(reason, self.path, self.record, key)

    def has(self, key):
        return key in self.f

    def get(self, key, kind, count=None):
        if key not in self.f:
            raise self.error(key, "missing key")
        v = self.f[key]
        got = "bytes" if isinstance(v, list) else v.dtype.kind
        if got == "f" and len(v) == 0 and kind != "f":
            v = np.zeros((0,), np.int64 if kind == "i" else np.float32)
            got = kind
        if got != kind:
            names = {"f": "float", "i": "int64", "bytes": "bytes"}
            raise self.error(key, f"expected a {names[kind]} list, got {names[got]}")
        if count is not None and len(v) != count:
            raise self.error(key, f"expected {count} values, got {len(v)}")
        return v

    def float(self, key, count=None):
        return self.get(key, "f", count)

    def int(self, key, count=None):
        return self.get(key, "i", count)

    def multiple(self, key, unit, kind):
        """A list whose length must be a (non-zero) multiple of `unit`."""
        v = self.get(key, kind)
        if len(v) == 0 or len(v) % unit:
            raise self.error(
                key, f"expected a positive multiple of {unit} values, got {len(v)}"
            )
        return v


def _time_concat(r, prefix, suffix, width, kind):
    """The past, current and future lists of `prefix/{part}/suffix`."""
    parts = []
    for part, steps in _PARTS:
        key = f"{prefix}/{part}/{suffix}"
        parts.append(r.get(key, kind, steps * width))
    return parts


_SIZES = ("length", "width", "height")


def _trajectory(r, n):
    valid_parts = [
        (p == 1).reshape(n, steps)
        for p, (_, steps) in zip(
            _time_concat(r, "state", "valid", n, "i"), _PARTS, strict=True
        )
    ]

    def state(suffix, kind):
        parts = _time_concat(r, "state", suffix, n, kind)
        shaped = [p.reshape(n, s) for p, (_, s) in zip(parts, _PARTS, strict=True)]
        if kind == "f":
            for a, ok, (part, _) in zip(shaped, valid_parts, _PARTS, strict=True):
                key = f"state/{part}/{suffix}"
                _common.check_finite(a, ok, r.path, r.record, key, _AXES)
                if suffix in _SIZES:
                    _common.check_positive(a, ok, r.path, r.record, key, _AXES)
        return np.concatenate(shaped, axis=1)

    fields = {dst: state(src, "f") for src, dst in _STATE_FLOATS.items()}
    fields["timestamp_micros"] = state("timestamp_micros", "i")
    valid = np.concatenate(valid_parts, axis=1)
    return fields, valid


_AXES = ("object", "step")


def _traffic_lights(r, cap):
    lk = "traffic_light_state/current/state"
    n_l = len(r.int(lk))
    if n_l == 0:
        raise r.error(lk, "expected at least one traffic-light slot, got 0")

    def tl(suffix, kind):
        parts = _time_concat(r, "traffic_light_state", suffix, n_l, kind)
        shaped = [p.reshape(s, n_l) for p, (_, s) in zip(parts, _PARTS, strict=True)]
        return np.concatenate(shaped, axis=0).T  # time-major (T, L) -> (L, T)

    valid = tl("valid", "i") == 1
    out = {k: tl(k, "f") for k in ("x", "y", "z")}
    state = tl("state", "i")
    lane = tl("id", "i")
    _check_lights(r, valid, out, state)
    kept = valid[:cap].any(-1).sum()
    if valid.any(-1).sum() > kept:
        _common.warn_truncation(
            "traffic-light slots",
            int(valid.any(-1).sum() - kept),
            int(kept),
            r.path,
            r.record,
        )

    def fitf(a, fill, dtype):
        return _common.fit(np.where(valid, a, fill), cap, fill).astype(dtype)

    return dt.TrafficLights(
        x=fitf(out["x"], -1.0, np.float32),
        y=fitf(out["y"], -1.0, np.float32),
        z=fitf(out["z"], -1.0, np.float32),
        state=fitf(state, -1, np.int32),
        lane_ids=fitf(lane, -1, np.int32),
        valid=_common.fit(valid, cap, False),
    )


def _check_lights(r, valid, xyz, state):
    """Value checks of the (L, T) light arrays, reported per time part."""
    start = 0
    for part, steps in _PARTS:
        sl = slice(start, start + steps)
        ok = valid[:, sl].T  # the record is time-major
        for k in ("x", "y", "z"):
            key = f"traffic_light_state/{part}/{k}"
            _common.check_finite(
                xyz[k][:, sl].T, ok, r.path, r.record, key, ("step", "light")
            )
        _common.check_in(
            state[:, sl].T,
            _common.LIGHT_STATES,
            ok,
            r.path,
            r.record,
            f"traffic_light_state/{part}/state",
            "light state",
            ("step", "light"),
        )
        start += steps


def _roadgraph(r, cap):
    vk = "roadgraph_samples/valid"
    n_r = len(r.int(vk))
    if n_r == 0:
        raise r.error(vk, "expected roadgraph samples, got 0")
    xyz = r.float("roadgraph_samples/xyz", 3 * n_r).reshape(n_r, 3)
    d = r.float("roadgraph_samples/dir", 3 * n_r).reshape(n_r, 3)
    types = r.int("roadgraph_samples/type", n_r)
    ids = r.int("roadgraph_samples/id", n_r)
    valid = r.int(vk) == 1
    for key, a in (("roadgraph_samples/xyz", xyz), ("roadgraph_samples/dir", d)):
        _common.check_finite(
            a, valid[:, None], r.path, r.record, key, ("sample", "coordinate")
        )
    _common.check_in(
        types,
        _common.ROADGRAPH_TYPES,
        valid,
        r.path,
        r.record,
        "roadgraph_samples/type",
        "roadgraph type",
        ("sample",),
    )
    n_valid = int(valid.sum())
    kept = int(valid[:cap].sum())
    if kept < n_valid:
        _common.warn_truncation(
            f"roadgraph samples ({n_r} in record)",
            n_valid - kept,
            kept,
            r.path,
            r.record,
        )

    def f(a, fill, dtype):
        return _common.fit(np.where(valid, a, fill), cap, fill).astype(dtype)

    return dt.RoadgraphPoints(
        x=f(xyz[:, 0], -1.0, np.float32),
        y=f(xyz[:, 1], -1.0, np.float32),
        z=f(xyz[:, 2], -1.0, np.float32),
        dir_x=f(d[:, 0], -1.0, np.float32),
        dir_y=f(d[:, 1], -1.0, np.float32),
        dir_z=f(d[:, 2], -1.0, np.float32),
        types=f(types, -1, np.int32),
        ids=f(ids, -1, np.int32),
        valid=_common.fit(valid, cap, False),
    )


def _paths(r, config: DatasetConfig):
    p_cap, q_cap = config.num_paths, config.num_points_per_path
    ok = "path_samples/on_route"
    if not (config.include_sdc_paths and r.has(ok)):
        return _common.empty_paths(p_cap, q_cap)
    n_p = len(r.int(ok))
    vk = "path_samples/valid"
    valid = r.multiple(vk, max(n_p, 1), "i")
    n_q = len(valid) // max(n_p, 1)
    valid = valid.reshape(n_p, n_q) == 1
    xyz = r.float("path_samples/xyz", 3 * n_p * n_q).reshape(n_p, n_q, 3)
    ids = r.int("path_samples/id", n_p * n_q).reshape(n_p, n_q)
    arc = r.float("path_samples/arc_length", n_p * n_q).reshape(n_p, n_q)
    on_route = r.int(ok, n_p).reshape(n_p, 1) == 1
    for key, a, ok_mask in (
        ("path_samples/xyz", xyz, valid[..., None]),
        ("path_samples/arc_length", arc, valid),
    ):
        _common.check_finite(
            a, ok_mask, r.path, r.record, key, ("path", "point", "coordinate")
        )
    kept = int(valid[:p_cap, :q_cap].sum())
    if kept < valid.sum():
        _common.warn_truncation(
            "sdc path samples", int(valid.sum()) - kept, kept, r.path, r.record
        )

    def f(a, fill, dtype):
        a = np.where(valid, a, fill)
        return _common.fit(_common.fit(a, p_cap, fill, 0), q_cap, fill, 1).astype(dtype)

    return dt.Paths(
        x=f(xyz[..., 0], -1.0, np.float32),
        y=f(xyz[..., 1], -1.0, np.float32),
        z=f(xyz[..., 2], -1.0, np.float32),
        ids=f(ids, -1, np.int32),
        valid=_common.fit(_common.fit(valid, p_cap, False, 0), q_cap, False, 1),
        arc_length=f(arc, -1.0, np.float32),
        on_route=_common.fit(on_route, p_cap, False, 0),
    )


def features_to_state(
    features: Mapping[str, FeatureValue],
    config: DatasetConfig = DatasetConfig(),
    path: str | os.PathLike | None = None,
    record: int | None = None,
) -> dt.SimulatorState:
    """Decoded tf.Example features -> unbatched `SimulatorState` at t = 10."""
    r = _Reader(features, path, record)
    n = len(r.float("state/id"))
    if n == 0:
        raise r.error("state/id", "expected at least one object slot, got 0")
    ids = r.float("state/id", n)
    types = r.float("state/type", n)
    is_sdc = r.int("state/is_sdc", n) == 1
    ttp = r.int("state/tracks_to_predict", n)
    ooi = r.int("state/objects_of_interest", n) == 1
    n_sdc = int(is_sdc.sum())
    if n_sdc != 1:
        raise r.error("state/is_sdc", f"expected exactly one SDC, got {n_sdc}")
    fields, valid = _trajectory(r, n)

    exists = ttp != -1
    exists[is_sdc] = True
    _common.check_in(
        types,
        _common.OBJECT_TYPES,
        exists,
        path,
        record,
        "state/type",
        "object type",
        ("object",),
    )
    _common.check_finite(ids, exists, path, record, "state/id", ("object",))
    now = dt.CURRENT_INDEX
    keep = _common.select_objects(
        config.max_num_objects,
        exists,
        is_sdc,
        (ttp == 1) | ooi,
        np.stack([fields["x"], fields["y"]], -1),
        valid,
        now,
        path,
        record,
    )
    # Slots beyond the real tracks (padding rows) come after them, in order.
    pad_rows = np.nonzero(~exists)[0]
    rows = np.concatenate([keep, pad_rows])[: config.max_num_objects]
    a = config.max_num_objects

    def take(x, fill):
        return _common.fit(x[rows], a, fill)

    traj = _common.build_trajectory(
        {k: take(v, -1) for k, v in fields.items()}, take(valid, False)
    )
    row_real = take(exists, False)
    meta = dt.ObjectMetadata(
        ids=np.where(row_real, take(ids, -1), -1).astype(np.int32),
        object_types=np.where(row_real, take(types, -1), -1).astype(np.int32),
        is_sdc=take(is_sdc, False),
        is_modeled=take(ttp == 1, False),
        is_valid=row_real,
        objects_of_interest=take(ooi, False),
        is_controlled=np.zeros((a,), bool),
    )
    scenario_id = ""
    if r.has("scenario/id"):
        raw = r.get("scenario/id", "bytes", 1)[0]
        try:
            scenario_id = raw.decode("ascii")
        except UnicodeDecodeError:
            raise r.error("scenario/id", f"not ASCII: {raw!r}") from None
    return _common.assemble_state(
        traj,
        meta,
        _roadgraph(r, config.max_num_rg_points),
        _traffic_lights(r, config.num_traffic_lights),
        _paths(r, config),
        scenario_id,
        dt.CURRENT_INDEX,
        path,
        record,
    )


def load_womd_example_bytes(
    data: bytes,
    config: DatasetConfig = DatasetConfig(),
    path: str | os.PathLike | None = None,
    record: int | None = None,
) -> dt.SimulatorState:
    """Serialized WOMD tf.Example -> unbatched `SimulatorState` (numpy leaves).

    Args:
      data: the record payload.
      config: capacities (objects, roadgraph samples, lights, paths).
      path, record: where the bytes came from, for error messages.

    Raises:
      DataError: undecodable proto, missing key, wrong list length or type,
        no SDC or more than one, NaN or inf in a valid slot, an object type,
        roadgraph type or light state outside WOMD's enums, a non-positive object
        size at a valid step (the message names the key and the index).
    """
    return features_to_state(decode_example(data, path, record), config, path, record)
