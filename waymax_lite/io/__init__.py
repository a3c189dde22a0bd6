"""TensorFlow-free WOMD readers and compact dataset shards for waymax_lite.

Readers run on the host with numpy: every `SimulatorState` they return holds
numpy arrays (unbatched, capacities from `DatasetConfig`, `timestep` = the
current index 10). Bad input raises `DataError` (a `ValueError`) whose message
names the file, the record index and the field; cutting valid data to capacity
raises a `TruncationWarning` (one per scene and kind).

Typical use::

    from waymax_lite import io
    for state in io.load_womd("validation_tfexample.tfrecord-*"):
        ...
    io.write_shard("val-00000.npz", states)
    batch, extra = io.read_shard("val-00000.npz")
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

from waymax_lite import datatypes as _dt
from waymax_lite.config import DatasetConfig
from waymax_lite.io._common import TruncationWarning
from waymax_lite.io.errors import DataError
from waymax_lite.io.shards import read_shard, shard_size, write_shard
from waymax_lite.io.tfrecord import (
    expand_paths,
    iter_records,
    masked_crc32c,
    read_record_at,
    read_tfrecord,
    record_offsets,
    write_tfrecord,
)
from waymax_lite.io.womd_example import (
    decode_example,
    encode_example,
    load_womd_example_bytes,
)
from waymax_lite.io.womd_scenario import (
    decode_scenario,
    load_scenario_bytes,
    resample_polyline,
)

__all__ = [
    "DataError",
    "TruncationWarning",
    "decode_example",
    "decode_scenario",
    "detect_format",
    "encode_example",
    "expand_paths",
    "iter_records",
    "load_scenario_bytes",
    "load_womd",
    "load_womd_bytes",
    "load_womd_example_bytes",
    "masked_crc32c",
    "read_record_at",
    "read_shard",
    "read_tfrecord",
    "record_offsets",
    "resample_polyline",
    "shard_size",
    "write_shard",
    "write_tfrecord",
]

_FORMATS = ("auto", "example", "scenario")


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(data) or shift > 63:
            raise ValueError("bad varint")
        b = data[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7


def detect_format(data: bytes, path=None, record=None) -> str:
    """'example' or 'scenario', from the top-level protobuf fields of a record.

    A tf.Example has only field 1 (length-delimited `Features`); a Scenario has
    other top-level fields (tracks = 2, map features = 8, ...) or an unpacked
    `timestamps_seconds` (field 1, fixed64).

    Raises:
      DataError: not a protobuf message.
    """
    data = bytes(data)
    pos, n = 0, len(data)
    try:
        while pos < n:
            key, pos = _varint(data, pos)
            number, wire = key >> 3, key & 7
            if number != 1 or wire != 2:
                if number == 0 or wire in (3, 4, 6, 7):
                    raise ValueError(f"bad tag {key}")
                return "scenario"
            length, pos = _varint(data, pos)
            pos += length
            if pos > n:
                raise ValueError("truncated field")
    except ValueError as e:
        raise DataError(f"undecodable record: {e}", path, record, "<proto>") from None
    if n == 0:
        raise DataError("empty record", path, record, "<proto>")
    return "example"


def load_womd_bytes(
    data: bytes,
    config: DatasetConfig = DatasetConfig(),
    format: str = "auto",
    roadgraph_spacing: float = 1.0,
    path: str | os.PathLike | None = None,
    record: int | None = None,
) -> _dt.SimulatorState:
    """One serialized tf.Example or Scenario -> unbatched `SimulatorState`."""
    if format not in _FORMATS:
        raise ValueError(f"format must be one of {_FORMATS}, got {format!r}")
    if format == "auto":
        format = detect_format(data, path, record)
    if format == "example":
        return load_womd_example_bytes(data, config, path, record)
    return load_scenario_bytes(data, config, roadgraph_spacing, path, record)


def load_womd(
    paths_or_glob: str | os.PathLike | Iterable[str | os.PathLike],
    config: DatasetConfig = DatasetConfig(),
    format: str = "auto",
    roadgraph_spacing: float = 1.0,
) -> Iterator[_dt.SimulatorState]:
    """Streams scenarios from TFRecord files, lazily, one record at a time.

    Args:
      paths_or_glob: a file, a glob pattern (e.g. ``"val.tfrecord-*"``) or a list
        of either; files are read in sorted order.
      config: capacities and `check_crc`.
      format: 'auto' (detected per record), 'example' (tf.Example) or 'scenario'.
      roadgraph_spacing: resampling step [m] for Scenario map features.

    Yields:
      Unbatched `SimulatorState`s with numpy leaves.
    """
    if format not in _FORMATS:
        raise ValueError(f"format must be one of {_FORMATS}, got {format!r}")
    for path, index, data in iter_records(paths_or_glob, check_crc=config.check_crc):
        yield load_womd_bytes(data, config, format, roadgraph_spacing, path, index)
