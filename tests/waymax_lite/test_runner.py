"""`runner.evaluate_policy` on distinct scenes with known, mixed outcomes."""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from _scenes import straight_road_scene  # noqa: E402

from waymax_lite import evaluation, rollout, runner  # noqa: E402

# The band -2 < y < 6 is on-road. Log playback of the SDC and of the others:
SCENES = [
    # clean: SDC alone in its lane
    ("clean", dict(speeds=(10.0, 6.0), starts=(0.0, 60.0), lanes=(0.0, 3.5))),
    # collision: a stopped car 30 m ahead in the SDC's lane
    ("crash", dict(speeds=(10.0, 0.0), starts=(0.0, 30.0), lanes=(0.0, 0.0))),
    # offroad: the SDC drives along y = -3, its box across the kerb at y = -2
    ("offroad", dict(speeds=(10.0, 6.0), starts=(0.0, 60.0), lanes=(-3.0, 3.5))),
    # clean again, another speed
    ("clean2", dict(speeds=(5.0, 6.0), starts=(0.0, 80.0), lanes=(0.0, 3.5))),
]
EXPECT_CR = [0.0, 1.0, 0.0, 0.0]
EXPECT_OR = [0.0, 0.0, 1.0, 0.0]


@pytest.fixture(scope="module")
def result():
    states = [straight_road_scene(scenario_id=n, **kw) for n, kw in SCENES]
    return runner.evaluate_policy(
        states,
        runner.builtin_sdc_actor("log"),
        rollout.RolloutConfig(agents="log"),
        batch_size=3,  # a full batch, then a padded one
        progress=False,
    )


def test_episodes_keep_scenario_order(result):
    ep = result.episodes
    assert result.scenario_ids == [n for n, _ in SCENES]
    np.testing.assert_array_equal(ep["CR"], EXPECT_CR)
    np.testing.assert_array_equal(ep["OR"], EXPECT_OR)
    assert len(ep["PR"]) == len(SCENES)
    # Log playback reaches the log's end.
    np.testing.assert_allclose(ep["PR"], 1.0, atol=1e-5)
    # AR: an episode counts only without collision and offroad.
    key = evaluation.ar_key(0.95)
    np.testing.assert_array_equal(ep[key], [1.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(ep["intention"], evaluation.STRAIGHT)


def test_summary_aggregates_the_mixed_outcomes(result):
    s = result.summary
    assert s["CR"] == pytest.approx(25.0)
    assert s["OR"] == pytest.approx(25.0)
    assert s["AR[95:75]"] == pytest.approx(50.0)
    assert result.scenario_steps == len(SCENES) * rollout.RolloutConfig().num_steps


def test_nuplan_scores_follow_the_outcomes(result):
    from waymax_lite import nuplan

    cls = result.episodes[nuplan.CLS_KEY]
    # Crash into a stopped car: at fault -> 0; the offroad scene's box crosses the
    # kerb by 1 m (> 0.3 m) -> DAC 0; the clean scenes keep NAC and DAC.
    np.testing.assert_array_equal(result.episodes[nuplan.NAC], [1.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(result.episodes[nuplan.DAC], [1.0, 1.0, 0.0, 1.0])
    assert cls[1] == 0.0 and cls[2] == 0.0
    assert cls[0] > 0.5 and cls[3] > 0.5
    assert result.summary[nuplan.CLS_KEY] == pytest.approx(100 * np.mean(cls))
    assert set(result.summary["cls_terms"]) == set(nuplan.TERM_KEYS)


def test_nuplan_score_can_be_turned_off():
    from waymax_lite import nuplan

    states = [straight_road_scene(scenario_id=n, **kw) for n, kw in SCENES[:1]]
    res = runner.evaluate_policy(
        states,
        runner.builtin_sdc_actor("log"),
        rollout.RolloutConfig(agents="log"),
        batch_size=1,
        progress=False,
        nuplan_score=False,
    )
    assert nuplan.CLS_KEY not in res.episodes and nuplan.CLS_KEY not in res.summary


@pytest.mark.parametrize(
    ("num", "batch_size", "multiple", "sizes"),
    [
        (4, 3, 1, [3, 3]),  # the last batch is padded to the full size
        (2, 32, 1, [2]),  # fewer scenes than one batch: no padding to 32
        (3, 32, 2, [4]),  # ... only up to a multiple of the devices
        (3, 3, 2, [3]),  # never beyond the batch size asked for
    ],
)
def test_batches_pad_the_last_one_and_a_lone_short_one_only_to_the_devices(
    num, batch_size, multiple, sizes
):
    states = [straight_road_scene(scenario_id=f"s{i}") for i in range(num)]
    got = list(runner._indexed_batches(enumerate(states), batch_size, multiple))
    assert [len(b.timestep) for b, _ in got] == sizes
    assert [i for _, idx in got for i in idx] == list(range(num))
    last, idx = got[-1]
    # Padding repeats the last real scenario.
    ids = np.asarray(last.scenario_id)
    assert all((ids[k] == ids[len(idx) - 1]).all() for k in range(len(idx), len(ids)))
    assert len(idx) == 1 or (ids[0] != ids[len(idx) - 1]).any()
