"""The one error class raised by the WOMD readers and the shard reader."""

from __future__ import annotations

import os


class DataError(ValueError):
    """Bad input data: damaged file, wrong field shape, missing key, bad proto.

    The message always names the file, the record index and the field, e.g.
    ``"file.tfrecord: record 0: field 'state/past/x': expected 1280 values, got 1279"``.

    Attributes:
      path: the file (or a description of the in-memory source).
      record: the 0-based record index inside the file, or None.
      field: the offending field / array name, or None.
      reason: the bare reason, without the location prefix.
    """

    def __init__(
        self,
        reason: str,
        path: str | os.PathLike | None = None,
        record: int | None = None,
        field: str | None = None,
    ):
        self.path = None if path is None else os.fspath(path)
        self.record = record
        self.field = field
        self.reason = reason
        super().__init__(_format(reason, self.path, record, field))

    def __reduce__(self):  # keeps the fields through pickling (worker processes)
        return type(self), (self.reason, self.path, self.record, self.field)


def _format(reason, path, record, field) -> str:
    parts = [str(path) if path is not None else "<bytes>"]
    if record is not None:
        parts.append(f"record {record}")
    parts.append(f"field {field!r}" if field is not None else "field <unknown>")
    return ": ".join(parts) + f": {reason}"
