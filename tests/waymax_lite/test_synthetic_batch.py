"""`generate_windows_batch` (episodes stepped together) equals `generate_windows`."""

from __future__ import annotations

import hashlib

import pytest
from test_synthetic_pins import EPISODE, PINNED_EPISODE, update_digest

from waymax_lite import synthetic as S
from waymax_lite.synthetic import windows


def digest(windows) -> str:
    h = hashlib.sha256()
    for flat, info in windows:
        update_digest(h, flat, info)
    return h.hexdigest()


def test_batched_episodes_equal_the_pinned_and_the_single_ones():
    split, index, num_windows, stride = EPISODE
    cfg = S.SyntheticConfig()
    others = [index + 1, 7]
    batch = S.generate_windows_batch(split, [index, *others], cfg, num_windows, stride)
    assert digest(batch[0]) == PINNED_EPISODE
    for i, got in zip(others, batch[1:], strict=True):
        want = S.generate_windows(split, i, cfg, num_windows, stride)
        assert digest(got) == digest(want)


def test_batched_redraws_follow_the_single_episode(monkeypatch):
    """A rejected episode is re-drawn alone; the others keep their first draw."""
    window = windows.window

    def reject_first_attempt_of_2(cfg, ep, *args):
        if ep.key.index == 2 and ep.key.attempt == 0:
            return "rejected by the test"
        return window(cfg, ep, *args)

    monkeypatch.setattr(windows, "window", reject_first_attempt_of_2)
    cfg = S.SyntheticConfig()
    batch = S.generate_windows_batch("synthetic-dev", [1, 2, 3], cfg, 2, 30)
    assert [w[0][1].attempts for w in batch] == [1, 2, 1]
    for i, got in zip([1, 2, 3], batch, strict=True):
        want = S.generate_windows("synthetic-dev", i, cfg, 2, 30)
        assert digest(got) == digest(want)


def test_batched_episode_rejected_in_all_attempts_is_empty(monkeypatch):
    monkeypatch.setattr(windows, "window", lambda *a: "rejected by the test")
    cfg = S.SyntheticConfig(max_attempts=2)
    assert S.generate_windows_batch("synthetic-dev", [4], cfg) == [[]]
    with pytest.raises(S.GenerationError):
        S.generate_windows("synthetic-dev", 4, cfg)
