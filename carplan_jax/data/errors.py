"""The input pipeline's error: a `waymax_lite.io.DataError` (one hierarchy).

Catching `waymax_lite.io.DataError` catches both the readers' errors (a damaged
record, a missing field) and the pipeline's (an empty glob, a benchmark split
asked for training, a store inconsistent with the config).
"""

from __future__ import annotations

import os

from waymax_lite.io import errors as _io_errors


class DataError(_io_errors.DataError):
    """A data source is unreadable, empty or inconsistent with the config.

    The message names the file, record and field when they are known, and is
    the bare reason otherwise.
    """

    def __init__(
        self,
        reason: str,
        path: str | os.PathLike | None = None,
        record: int | None = None,
        field: str | None = None,
    ):
        super().__init__(reason, path, record, field)
        if path is None and record is None and field is None:
            self.args = (reason,)
