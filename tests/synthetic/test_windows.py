"""Several WOMD-layout windows per simulated episode, and the synthetic-dev split."""

import functools

import numpy as np
import pytest

from waymax_lite import datatypes
from waymax_lite import synthetic as S
from waymax_lite.synthetic import splits

CFG = S.SyntheticConfig()
STRIDE = 10


@functools.cache
def _windows(index, num=4, stride=STRIDE):
    return S.generate_windows("synthetic-train", index, CFG, num, stride)


def test_one_window_is_generate_flat_bit_for_bit():
    a, _ = S.generate_flat("synthetic-train", 2, CFG)
    ((b, info),) = S.generate_windows("synthetic-train", 2, CFG, num_windows=1)
    assert info.window == 0
    for k, v in a.items():
        if isinstance(v, dict):
            for kk in v:
                np.testing.assert_array_equal(v[kk], b[k][kk], err_msg=f"{k}/{kk}")
        else:
            np.testing.assert_array_equal(v, b[k])


def test_windows_are_valid_womd_layout_and_shifted_in_time():
    wins = _windows(4)
    assert len(wins) >= 2
    by_w = {info.window: flat for flat, info in wins}
    assert sorted(by_w) == sorted(set(by_w))  # each window at most once
    for flat in by_w.values():
        log = flat["log"]
        assert log["x"].shape[-1] == datatypes.NUM_TIMESTEPS
        sdc = int(np.argmax(flat["meta"]["is_sdc"]))
        assert log["valid"][sdc].all()  # full 91-step SDC track
        state = S.state_from_flat(flat)
        assert int(state.timestep) == datatypes.CURRENT_INDEX
    # Consecutive windows overlap: window w+1's step t is window w's step t+stride.
    w0, w1 = sorted(by_w)[:2]
    if w1 == w0 + 1:
        a, b = by_w[w0], by_w[w1]
        sa = int(np.argmax(a["meta"]["is_sdc"]))
        sb = int(np.argmax(b["meta"]["is_sdc"]))
        np.testing.assert_allclose(
            a["log"]["x"][sa, STRIDE:], b["log"]["x"][sb, :-STRIDE], atol=1e-6
        )
        # ... and the samples are distinct (another current state).
        assert not np.allclose(a["log"]["x"][sa, 10], b["log"]["x"][sb, 10])


def test_windows_are_deterministic_and_independent_of_each_other():
    a = _windows(4)
    b = S.generate_windows("synthetic-train", 4, CFG, 4, STRIDE)
    assert [i.window for _, i in a] == [i.window for _, i in b]
    for (fa, _), (fb, _) in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa["meta"]["ids"], fb["meta"]["ids"])
        np.testing.assert_array_equal(fa["log"]["y"], fb["log"]["y"])


def test_traffic_lights_follow_the_window_time():
    wins = {i.window: f for f, i in _windows(4)}
    w0, w1 = sorted(wins)[:2]
    shift = (w1 - w0) * STRIDE
    a, b = wins[w0]["lights"], wins[w1]["lights"]
    if a["valid"].any():
        np.testing.assert_array_equal(a["state"][:, shift:], b["state"][:, :-shift])


def test_bad_window_arguments():
    with pytest.raises(ValueError, match="num_windows"):
        S.generate_windows("synthetic-train", 0, CFG, num_windows=0)


def test_dev_split_is_disjoint_from_train_val_test():
    names = ("synthetic-train", "synthetic-dev", "synthetic-val", "synthetic-test")
    seeds = {n: splits.get_split(n).seed for n in names}
    assert len(set(seeds.values())) == len(names)
    codes = {splits.get_split(n).code for n in names}
    assert len(codes) == len(names)
    assert splits.get_split("synthetic-dev").size == 1000
    # The first draws of every index differ between dev and each other split.
    for k in range(50):
        dev = splits.scenario_rng("synthetic-dev", k).integers(0, 2**62, 4)
        for n in names:
            if n != "synthetic-dev":
                other = splits.scenario_rng(n, k).integers(0, 2**62, 4)
                assert not np.array_equal(dev, other)
    a, _ = S.generate_flat("synthetic-dev", 0, CFG)
    b, _ = S.generate_flat("synthetic-val", 0, CFG)
    assert not np.array_equal(a["log"]["x"], b["log"]["x"])
    assert S.scenario_id("synthetic-dev", 3).startswith("sd-")
