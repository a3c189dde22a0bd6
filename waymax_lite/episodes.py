"""Per-scenario episode records of an evaluation: a JSON-lines log written as the
run goes, resume without recomputing, and the exact merge over processes.

A log file holds one header line (`{"run": identity}`: what was evaluated, so a
resume never mixes two runs) and then one line per finished scenario::

    {"index": 17, "scenario_id": "...", "values": {"OR": 0.0, "AR[95:75]": 1.0, ...}}

Values are the per-episode results of `runner.evaluate_policy` (float32 /
int32 values survive JSON bit for bit), so a summary aggregated from the log
equals the uninterrupted run's. A line cut short by a killed run is dropped
(and overwritten) on reopening.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from waymax_lite.distributed import allgather_json

__all__ = ["EpisodeLog", "episodes_from_rows", "gather_rows", "rows_from_batch"]

INDEX_KEY = "index"
ID_KEY = "scenario_id"
VALUES_KEY = "values"
# Per-episode values kept as integers; booleans stay booleans, the rest float32.
INT_KEYS = ("intention",)


def _dtype(key: str, example: Any) -> np.dtype:
    if isinstance(example, bool):
        return np.dtype(bool)
    return np.dtype(np.int32 if key in INT_KEYS else np.float32)


class EpisodeLog:
    """An append-only JSON-lines log of finished scenarios (see the module doc).

    Args:
      path: the file (created with its parents when missing).
      identity: JSON-serialisable description of the run; an existing file
        with another identity raises instead of being resumed.

    Raises:
      ValueError: the file belongs to another run, or a line is corrupt (not
        the last one), naming the file and the line.
    """

    def __init__(self, path: str | os.PathLike, identity: Mapping[str, Any]):
        self.path = pathlib.Path(path)
        self.identity = json.loads(json.dumps(dict(identity)))
        self.rows: dict[int, dict[str, Any]] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size:
            self._read()
        else:
            with open(self.path, "w") as f:
                f.write(json.dumps({"run": self.identity}) + "\n")

    def _read(self) -> None:
        raw = self.path.read_bytes()
        lines = raw.split(b"\n")
        complete = raw.endswith(b"\n")
        keep = len(raw) if complete else len(raw) - len(lines[-1])
        if not complete:  # the run was killed while writing its last line
            lines = lines[:-1]
        lines = [ln for ln in lines if ln.strip()]
        try:
            header = json.loads(lines[0])["run"]
        except (IndexError, KeyError, ValueError):
            raise ValueError(
                f"{self.path}: line 1 is not an episode-log header"
            ) from None
        if header != self.identity:
            diff = sorted(
                k
                for k in set(header) | set(self.identity)
                if header.get(k) != self.identity.get(k)
            )
            raise ValueError(
                f"{self.path} holds another run (differs in {diff}); delete it or "
                "choose another directory to start afresh"
            )
        for n, line in enumerate(lines[1:], start=2):
            try:
                row = json.loads(line)
                self.rows[int(row[INDEX_KEY])] = row
            except (KeyError, ValueError, TypeError):
                raise ValueError(f"{self.path}: line {n} is corrupt") from None
        if not complete:
            with open(self.path, "r+b") as f:
                f.truncate(keep)

    @property
    def done(self) -> frozenset[int]:
        """Indices of the scenarios already in the log."""
        return frozenset(self.rows)

    def append(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Writes finished scenarios (flushed, so a kill loses at most a line)."""
        rows = [dict(r) for r in rows]
        with open(self.path, "a") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        for row in rows:
            self.rows[int(row[INDEX_KEY])] = row


def rows_from_batch(
    episodes: Mapping[str, np.ndarray],
    indices: Sequence[int],
    scenario_ids: Sequence[str],
) -> list[dict[str, Any]]:
    """One row per scenario from per-episode arrays `{key: (n,)}` of a batch."""
    rows = []
    for j, (index, sid) in enumerate(zip(indices, scenario_ids, strict=True)):
        values = {k: np.asarray(v)[j].item() for k, v in episodes.items()}
        rows.append({INDEX_KEY: int(index), ID_KEY: str(sid), VALUES_KEY: values})
    return rows


def episodes_from_rows(
    rows: Iterable[Mapping[str, Any]],
) -> tuple[dict[str, np.ndarray], list[str], np.ndarray]:
    """`(episodes {key: (N,)}, scenario_ids, indices)` sorted by scenario index.

    Raises:
      ValueError: no rows, or rows with different keys.
    """
    rows = sorted(rows, key=lambda r: int(r[INDEX_KEY]))
    if not rows:
        raise ValueError("no finished scenarios to aggregate")
    keys = list(rows[0][VALUES_KEY])
    for r in rows:
        if list(r[VALUES_KEY]) != keys:
            raise ValueError(f"scenario {r[INDEX_KEY]} has other keys than the rest")
    first = rows[0][VALUES_KEY]
    episodes = {
        k: np.asarray([r[VALUES_KEY][k] for r in rows], _dtype(k, first[k]))
        for k in keys
    }
    ids = [str(r[ID_KEY]) for r in rows]
    return episodes, ids, np.asarray([int(r[INDEX_KEY]) for r in rows], np.int64)


def gather_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows of every process (one process: its own), deduplicated by index."""
    merged: dict[int, dict[str, Any]] = {}
    for part in allgather_json([dict(r) for r in rows]):
        for r in part:
            merged[int(r[INDEX_KEY])] = r
    return [merged[i] for i in sorted(merged)]
