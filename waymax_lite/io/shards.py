"""Compact fixed-shape dataset shards: a batched `SimulatorState` in one `.npz`.

A shard is a compressed `.npz` holding every leaf of a batched state under its
field path (e.g. ``log_trajectory/x``), optional extra arrays under
``extra/<name>``, and a ``__meta__`` JSON record (format version, batch size and
per-array dtype, shape and CRC32C of the raw bytes). Reading verifies every
checksum, so a shard reads back bit-identically or raises `DataError` naming the
file and the array.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import typing
import zipfile
import zlib
from collections.abc import Mapping, Sequence

import crc32c as _crc32c
import numpy as np

from waymax_lite import datatypes as dt
from waymax_lite.io.errors import DataError

FORMAT = "waymax_lite.shard"
VERSION = 1
_META = "__meta__"
_EXTRA = "extra/"


@functools.cache
def _layout(cls) -> tuple[tuple[str, type | None], ...]:
    """`(field name, nested dataclass or None)` for each field of `cls`."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        out.append((f.name, hint if dataclasses.is_dataclass(hint) else None))
    return tuple(out)


def _flatten(obj, prefix="") -> dict[str, np.ndarray]:
    out = {}
    for name, sub in _layout(type(obj)):
        value = getattr(obj, name)
        key = prefix + name
        if sub is not None:
            out.update(_flatten(value, key + "/"))
        else:
            out[key] = np.asarray(value)
    return out


def _unflatten(cls, arrays, path, prefix=""):
    kwargs = {}
    for name, sub in _layout(cls):
        key = prefix + name
        if sub is not None:
            kwargs[name] = _unflatten(sub, arrays, path, key + "/")
        elif key not in arrays:
            raise DataError("array missing from shard", path, None, key)
        else:
            kwargs[name] = arrays[key]
    return cls(**kwargs)


def _crc(a: np.ndarray) -> int:
    return _crc32c.crc32c(np.ascontiguousarray(a).tobytes())


def write_shard(
    path: str | os.PathLike,
    states: Sequence[dt.SimulatorState] | dt.SimulatorState,
    extra: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Writes scenarios as one compressed shard (atomically: temp file + rename).

    Args:
      path: output file (`.npz` is conventional; written as given).
      states: a list of unbatched states with equal capacities, or one state with
        a single leading batch dim `(B,)`; an unbatched state is a batch of 1.
      extra: more arrays to store (e.g. precomputed features), each with the
        batch size as its leading dim.
    """
    if isinstance(states, dt.SimulatorState):
        arrays = _flatten(states)
        if arrays["timestep"].ndim == 0:
            arrays = {k: v[None] for k, v in arrays.items()}
    else:
        states = list(states)
        if not states:
            raise ValueError("write_shard needs at least one state")
        flat = [_flatten(s) for s in states]
        arrays = {}
        for k in flat[0]:
            try:
                arrays[k] = np.stack([f[k] for f in flat])
            except ValueError as e:
                raise ValueError(f"states differ in shape at {k}: {e}") from None
    if arrays["timestep"].ndim != 1:
        raise ValueError(f"expected one batch dim, got {arrays['timestep'].shape}")
    batch = arrays["timestep"].shape[0]
    for name, value in (extra or {}).items():
        value = np.asarray(value)
        if value.ndim == 0 or value.shape[0] != batch or value.dtype == object:
            raise ValueError(
                f"extra {name!r}: need a numeric array with leading dim {batch}, got "
                f"{value.dtype} {value.shape}"
            )
        arrays[_EXTRA + name] = value
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "batch": int(batch),
        "arrays": {
            k: {"dtype": v.dtype.str, "shape": list(v.shape), "crc32c": _crc(v)}
            for k, v in arrays.items()
        },
    }
    arrays[_META] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError)


def shard_size(path: str | os.PathLike) -> int:
    """The number of scenarios in a shard, from its metadata alone.

    Raises:
      DataError: unreadable file or bad metadata (the message names the file).
    """
    path = os.fspath(path)
    npz, meta = _open(path)
    with npz:
        try:
            return int(meta["arrays"]["timestep"]["shape"][0])
        except Exception as e:  # noqa: BLE001 - any failure means a bad record
            raise DataError(f"bad shard metadata: {e}", path, None, _META) from None


def _open(path: str) -> tuple[typing.Any, dict]:
    """The open `.npz` (close it) and its parsed metadata, or a `DataError`."""
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError("no such file", path, None, "path") from None
    except _READ_ERRORS as e:
        raise DataError(f"not a readable shard: {e}", path, None, "<zip>") from None
    try:
        meta = json.loads(bytes(npz[_META]).decode())
        if meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format')!r}")
    except Exception as e:  # noqa: BLE001 - any failure means a bad record
        npz.close()
        raise DataError(f"bad shard metadata: {e}", path, None, _META) from None
    return npz, meta


def read_shard(
    path: str | os.PathLike,
) -> tuple[dt.SimulatorState, dict[str, np.ndarray]]:
    """Reads a shard written by `write_shard`.

    Returns:
      `(state, extra)`: a `SimulatorState` with one leading batch dim `(B,)` and
      numpy leaves, and the extra arrays by name.

    Raises:
      DataError: unreadable, truncated or damaged file, or a checksum, dtype or
        shape mismatch (the message names the file and the array).
    """
    path = os.fspath(path)
    npz, meta = _open(path)
    with npz:
        if meta.get("version") != VERSION:
            raise DataError(
                f"unsupported shard version {meta.get('version')}", path, None, _META
            )
        arrays = {}
        for name, info in meta["arrays"].items():
            try:
                a = npz[name]
            except _READ_ERRORS as e:
                raise DataError(
                    f"damaged or truncated array: {type(e).__name__}: {e}",
                    path,
                    None,
                    name,
                ) from None
            if a.dtype.str != info["dtype"] or list(a.shape) != info["shape"]:
                raise DataError(
                    f"expected {info['dtype']} {info['shape']}, got {a.dtype.str} "
                    f"{list(a.shape)}",
                    path,
                    None,
                    name,
                )
            if _crc(a) != info["crc32c"]:
                raise DataError("checksum mismatch (damaged shard)", path, None, name)
            arrays[name] = a
    state = _unflatten(dt.SimulatorState, arrays, path)
    extra = {k[len(_EXTRA) :]: v for k, v in arrays.items() if k.startswith(_EXTRA)}
    return state, extra
