"""Pins of the generated scenes: the benchmark splits must stay bit-identical.

The digests were computed with the generator as first published; any change
to the generator's arithmetic (e.g. a vectorised loop that sums in a different
order) changes them. A deliberate change of the scenes must version the
generator instead of updating these values for the benchmark splits.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from waymax_lite import synthetic as S

FIRST_SCENES = 3

# sha256 of `update_digest` over scenes 0, 1, 2 of each split (default config).
PINNED = {
    "synthetic-val": "8934bfcf53bfd7c867474f24d304215017464ae16da507e9b7aec3fe2311b7ee",
    "synthetic-dev": "524b3130e576d40e33df4556b94612eebbf4e17193db2fa5487b4d967f72c42d",
    "synthetic-test": (
        "87a1dfdd3b97731b886474b2445d24c704ee7fb45c734085eaee64c94d132fe6"
    ),
    "synthetic-train": (
        "e82fa77e427ddace0efa5e4abbbdc0e6be74cb0937e6e78274e5ff39c0aac9cc"
    ),
}
# All windows of one training episode (8 windows, stride 10: the store's setting).
EPISODE = ("synthetic-train", 5000, 8, 10)
PINNED_EPISODE = "7a5a63f7d9a383c8e2ac4384ea73f9fc142d76360d4355bb68fce7a53cd2f4ee"


def update_digest(h, flat: dict, info: S.ScenarioInfo) -> None:
    """Feeds one generated scene (arrays in sorted key order, plus its info) to `h`.

    Each array contributes its key, dtype, shape and C-order bytes, so a
    change of any value, dtype or padding changes the digest.
    """

    def feed(prefix, tree):
        for key in sorted(tree):
            val = tree[key]
            name = f"{prefix}/{key}"
            if isinstance(val, dict):
                feed(name, val)
                continue
            a = np.ascontiguousarray(val)
            h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())

    feed("", flat)
    facts = (
        info.scenario_id,
        info.layout,
        info.movement,
        info.intention,
        info.attempts,
        info.num_objects,
        info.dropped_overlap,
        info.dropped_offroad,
        info.raw_vehicle_offroad_steps,
        info.raw_vehicle_steps,
        info.sdc_lane_change,
        info.window,
    )
    h.update(repr(facts).encode())


def split_digest(split: str, num: int = FIRST_SCENES) -> str:
    h = hashlib.sha256()
    for k in range(num):
        update_digest(h, *S.generate_flat(split, k))
    return h.hexdigest()


def episode_digest(split, index, windows, stride) -> str:
    h = hashlib.sha256()
    for flat, info in S.generate_windows(
        split, index, S.SyntheticConfig(), windows, stride
    ):
        update_digest(h, flat, info)
    return h.hexdigest()


@pytest.mark.parametrize("split", sorted(PINNED))
def test_first_scenes_of_each_split_are_unchanged(split):
    assert split_digest(split) == PINNED[split]


def test_training_episode_windows_are_unchanged():
    assert episode_digest(*EPISODE) == PINNED_EPISODE


def test_digest_sees_a_one_ulp_change():
    flat, info = S.generate_flat("synthetic-val", 0)
    h0 = hashlib.sha256()
    update_digest(h0, flat, info)
    x = flat["log"]["x"]
    i = np.argmax(flat["log"]["valid"])
    x.flat[i] = np.nextafter(x.flat[i], np.float32(np.inf))
    h1 = hashlib.sha256()
    update_digest(h1, flat, info)
    assert h0.hexdigest() != h1.hexdigest()
