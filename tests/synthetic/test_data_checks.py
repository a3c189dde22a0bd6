"""Checks of the generated data with the waymax_lite metrics."""

import numpy as np
import pytest

from waymax_lite.synthetic import report


def _check(num, start=0):
    r = report.run_report(num, "synthetic-val", start=start, verbose=False)
    # SDC replayed from its log: no overlap and no offroad in >= 99 % of scenes
    assert r["sdc_clean_rate"] >= 0.99, r
    # other vehicles offroad in < 1 % of object-steps
    assert r["vehicle_offroad_rate"] < 0.01, r
    # plausible kinematics
    assert r["sdc_speed_max"] < 32.0
    assert -8.0 < r["sdc_accel"]["p0.1"] and r["sdc_accel"]["p99.9"] < 3.0
    assert r["vehicle_speed"]["p99.9"] < 32.0
    assert -8.0 < r["vehicle_accel"]["p0.1"] and r["vehicle_accel"]["p99.9"] < 3.0
    # every layout shows up and the intentions are not all one class
    assert sum(v > 0 for v in r["layouts"].values()) >= 6
    assert sum(v > 0 for v in r["intentions"].values()) >= 3
    assert sum(r["layouts"].values()) == num
    return r


@pytest.mark.usefixtures("xla_optimized")
def test_data_checks_60_scenes():
    _check(60)


# The generator is frozen and the 60 scenes above run the same checks in CI;
# this audit of 200 more (about 3 minutes) runs with `pytest -m exhaustive`.
@pytest.mark.exhaustive
@pytest.mark.usefixtures("xla_optimized")
def test_data_checks_200_more_scenes():
    r = _check(200, start=60)
    assert np.isfinite(r["gen_cpu_s_per_scene"])
