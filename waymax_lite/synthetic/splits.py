"""Named splits: scenario k of split s is a pure function of (split seed, k).

Roles: `synthetic-train` trains, `synthetic-dev` selects checkpoints in closed
loop, `synthetic-val` is the reported benchmark, `synthetic-test` is held out
from all tuning. Distinct seeds make the splits' scenario streams disjoint.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Split:
    """A named split: `seed` is the first SeedSequence entropy word."""

    name: str
    seed: int
    size: int | None  # None = unbounded
    code: str  # short prefix of the scenario ids


SPLITS = {
    "synthetic-train": Split("synthetic-train", 0x5EED_7A1, None, "st"),
    # Closed-loop checkpoint selection during training (never reported).
    "synthetic-dev": Split("synthetic-dev", 0x5EED_DE7, 1000, "sd"),
    "synthetic-val": Split("synthetic-val", 0x5EED_0FA1, 1000, "sv"),
    "synthetic-test": Split("synthetic-test", 0x5EED_7E57, 1000, "sx"),
}


def get_split(name: str) -> Split:
    try:
        return SPLITS[name]
    except KeyError:
        raise ValueError(
            f"unknown split {name!r}; expected one of {sorted(SPLITS)}"
        ) from None


def scenario_rng(split: str, index: int, attempt: int = 0) -> np.random.Generator:
    """The generator of scenario `index` of `split` (attempt > 0 for retries)."""
    sp = get_split(split)
    index = int(index)
    if index < 0 or (sp.size is not None and index >= sp.size):
        raise IndexError(
            f"index {index} out of range for split {split!r} (size {sp.size})"
        )
    entropy = [sp.seed, index] if attempt == 0 else [sp.seed, index, int(attempt)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def scenario_id(split: str, index: int) -> str:
    """A <= 16-character id, e.g. `sv-000000000123`."""
    return f"{get_split(split).code}-{int(index):013d}"


def parse_scenario_id(sid: str) -> tuple[str, int]:
    """`scenario_id`'s inverse: `'sv-0000000000123'` -> `('synthetic-val', 123)`."""
    code, sep, index = str(sid).partition("-")
    names = [s.name for s in SPLITS.values() if s.code == code]
    if not (sep and names and index.isdigit()):
        raise ValueError(
            f"{sid!r} is not a synthetic scenario id (e.g. 'sv-0000000000123')"
        )
    return names[0], int(index)
