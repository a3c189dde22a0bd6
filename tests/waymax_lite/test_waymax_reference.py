"""`compat="waymax"` against real Waymax rollouts of the shared tf.Example scene,
per step and per object (`_waymax_ref` runs the cases and holds the set-up):
(a) constant-speed SDC, every other object replaying its log; (b) the same SDC,
the other objects under Waymax's IDM route policy."""

from __future__ import annotations

import os

import _waymax_ref as W
import numpy as np
import pytest

POS_TOL = 1e-3  # [m], every object, every step (float32 rounding at ~400 m)
YAW_TOL = 1e-5  # [rad]
VEL_TOL = 1e-4  # [m/s]


@pytest.fixture(scope="module", autouse=True)
def _shared_files():
    missing = [p for p in (W.EXAMPLE, W.REFERENCE) if not p.exists()]
    if not missing:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but {missing[0]} is missing")
    pytest.skip(f"{missing[0]} not found (../shared is absent in this clone)")


def _check_case(case: str):
    ours, ref = W.run_case(case), W.reference(case)
    sl = slice(W.FIRST, None)
    # Validity: every object, every simulated step.
    mism = np.argwhere(ours["valid"][:, sl] != ref["valid"][:, sl])
    assert mism.size == 0, (
        f"case {case}: {len(mism)} validity mismatches, first (object, t) = "
        f"{(int(mism[0][0]), int(mism[0][1]) + W.FIRST)}"
    )
    both = ours["valid"][:, sl]
    for name, tol in (("x", POS_TOL), ("y", POS_TOL), ("yaw", YAW_TOL)):
        diff = ours[name][:, sl].astype(np.float64) - ref[name][:, sl]
        if name == "yaw":
            diff = W._wrap(diff)
        bad = np.argwhere(both & (np.abs(diff) > tol))
        assert bad.size == 0, (
            f"case {case}: {name} off by more than {tol} at {len(bad)} object-steps, "
            f"first (object, t) = {(int(bad[0][0]), int(bad[0][1]) + W.FIRST)}: "
            f"{float(diff[tuple(bad[0])]):.3g}"
        )
    for name in ("vel_x", "vel_y"):
        diff = np.abs(ours[name][:, sl] - ref[name][:, sl])
        assert float(np.where(both, diff, 0).max()) <= VEL_TOL, (case, name)
    # The SDC's per-step flags, t = 10..90 (the final state is scored).
    for flag in ("overlap", "offroad"):
        steps = np.flatnonzero(ours[flag] != ref[flag]) + 10
        assert steps.size == 0, f"case {case}: SDC {flag} differs at t = {steps}"
    return ours, ref


def test_case_a_log_playback_matches_waymax_per_step_and_object():
    ours, ref = _check_case("a")
    # Replayed objects copy the log, so they are Waymax's to the bit.
    others = np.arange(ours["x"].shape[0]) != ours["sdc"]
    for name in W.FIELDS:
        np.testing.assert_array_equal(ours[name][others], ref[name][others], name)
    # Objects leave and enter as logged: the validity changes after t = 10.
    assert (ref["valid"][:, 11:] != ref["valid"][:, 10:11]).sum() > 1000
    assert ref["overlap"].any()


def test_case_b_idm_matches_waymax_per_step_and_object():
    ours, ref = _check_case("b")
    c = W.compare(ours, ref)
    assert c["pos_max"][0] <= 1e-3  # every object after one step
    assert c["within_05"][-1] == 1.0  # at t = 90
    # The IDM agents really moved off their logs (else the test proves little).
    moved = np.hypot(
        ref["x"][:, 90] - ref["x"][:, 10], ref["y"][:, 90] - ref["y"][:, 10]
    )
    assert (moved[ref["valid"][:, 90]] > 20.0).sum() >= 10
    assert ref["overlap"].sum() == 42  # t = 47..88, as the README says
