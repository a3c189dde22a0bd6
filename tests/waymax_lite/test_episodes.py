"""Per-scenario episode logs: written as a run goes, resumed, merged over processes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from waymax_lite import cli, episodes, evaluation, io, rollout, runner

IDENT = {"policy": "x", "data": "synthetic-val"}


def _rows(n, start=0):
    rng = np.random.default_rng(start)
    ep = {
        "OR": rng.integers(0, 2, n).astype(np.float32),
        "PR": rng.random(n, dtype=np.float32) * np.float32(1e-3) + np.float32(0.1),
        "intention": rng.integers(0, 5, n).astype(np.int32),
        "flag": rng.random(n) > 0.5,
    }
    idx = list(range(start, start + n))
    return ep, episodes.rows_from_batch(ep, idx, [f"s{i}" for i in idx])


def test_rows_survive_json_bit_for_bit(tmp_path):
    ep, rows = _rows(7)
    log = episodes.EpisodeLog(tmp_path / "e.jsonl", IDENT)
    log.append(rows[:4])
    log.append(rows[4:])
    again = episodes.EpisodeLog(tmp_path / "e.jsonl", IDENT)
    assert again.done == frozenset(range(7))
    got, ids, idx = episodes.episodes_from_rows(reversed(list(again.rows.values())))
    assert ids == [f"s{i}" for i in range(7)] and idx.tolist() == list(range(7))
    for k, v in ep.items():
        assert got[k].dtype == v.dtype, k
        assert got[k].tobytes() == v.tobytes(), k


def test_a_log_of_another_run_is_refused(tmp_path):
    episodes.EpisodeLog(tmp_path / "e.jsonl", IDENT)
    with pytest.raises(ValueError, match=r"e.jsonl holds another run.*\['policy'\]"):
        episodes.EpisodeLog(tmp_path / "e.jsonl", {**IDENT, "policy": "y"})


def test_a_line_cut_by_a_kill_is_dropped_and_a_corrupt_one_named(tmp_path):
    path = tmp_path / "e.jsonl"
    _, rows = _rows(3)
    episodes.EpisodeLog(path, IDENT).append(rows)
    raw = path.read_bytes()
    path.write_bytes(raw[:-7])  # killed while writing the last row
    log = episodes.EpisodeLog(path, IDENT)
    assert log.done == frozenset({0, 1})
    assert path.read_bytes().endswith(b"\n")  # the partial line is gone
    log.append(rows[2:])
    assert episodes.EpisodeLog(path, IDENT).done == frozenset({0, 1, 2})
    lines = path.read_text().splitlines()
    lines[2] = lines[2][:10]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="e.jsonl: line 3 is corrupt"):
        episodes.EpisodeLog(path, IDENT)


def test_rows_with_different_keys_are_refused():
    _, rows = _rows(2)
    del rows[1]["values"]["OR"]
    with pytest.raises(ValueError, match="scenario 1 has other keys"):
        episodes.episodes_from_rows(rows)
    with pytest.raises(ValueError, match="no finished scenarios"):
        episodes.episodes_from_rows([])


@pytest.fixture(scope="module")
def scenes():
    return list(cli.iter_scenarios("synthetic-val", 5))


@pytest.fixture(scope="module")
def actor():
    return runner.builtin_sdc_actor("constant_velocity")


@pytest.fixture(scope="module")
def whole(scenes, actor):
    return runner.evaluate_policy(
        scenes, actor, rollout.RolloutConfig(), batch_size=2, progress=False
    )


def _same(a, b):
    assert a.scenario_ids == b.scenario_ids
    assert a.summary == b.summary
    for k in a.episodes:
        assert a.episodes[k].tobytes() == b.episodes[k].tobytes(), k


def test_an_interrupted_evaluation_resumes_without_recomputing(
    tmp_path, scenes, actor, whole
):
    path = tmp_path / "run.jsonl"

    def dies_after_three():
        yield from scenes[:3]
        raise KeyboardInterrupt  # the run is killed while reading scene 3

    with pytest.raises(KeyboardInterrupt):
        runner.evaluate_policy(
            dies_after_three(), actor, batch_size=2, progress=False, episodes_path=path
        )
    logged = [json.loads(x)["index"] for x in path.read_text().splitlines()[1:]]
    assert logged == [0, 1]  # the finished batch was written as it went
    again = runner.evaluate_policy(
        scenes, actor, batch_size=2, progress=False, episodes_path=path
    )
    assert again.scenario_steps == 3 * rollout.RolloutConfig().num_steps
    _same(again, whole)
    # A rerun with nothing left to do reads the log alone.
    done = runner.evaluate_policy(
        iter(()), actor, batch_size=2, progress=False, episodes_path=path
    )
    assert done.scenario_steps == 0
    _same(done, whole)
    # Another run (here: another seed) may not resume this one's log.
    with pytest.raises(ValueError, match="holds another run"):
        runner.evaluate_policy(
            scenes, actor, batch_size=2, seed=1, progress=False, episodes_path=path
        )


def test_the_next_batch_is_read_while_the_previous_one_rolls_out(
    tmp_path, scenes, actor, whole
):
    path = tmp_path / "run.jsonl"
    logged_when_read = []

    def source():
        for s in scenes:
            logged = path.read_text().splitlines()[1:] if path.exists() else []
            logged_when_read.append(len(logged))
            yield s

    got = runner.evaluate_policy(
        source(), actor, batch_size=2, progress=False, episodes_path=path
    )
    # Scenes 2-3 (the second batch) are read before the first batch is scored
    # and logged; scene 4 after it (one batch in flight).
    assert logged_when_read == [0, 0, 0, 0, 2]
    _same(got, whole)


def test_process_shares_merge_into_the_single_process_result(
    tmp_path, scenes, actor, whole
):
    seen = []

    def source(keep):
        for i, s in enumerate(scenes):
            if keep(i):
                seen.append(i)
                yield i, s

    parts = [
        runner.evaluate_policy(
            source,
            actor,
            batch_size=2,
            progress=False,
            episodes_path=tmp_path / f"p{p}.jsonl",
            process_index=p,
            process_count=2,
        )
        for p in range(2)
    ]
    assert seen == [0, 2, 4, 1, 3]  # each process built only its own scenes
    assert [len(r.scenario_ids) for r in parts] == [3, 2]
    rows = [
        r
        for p in range(2)
        for r in episodes.EpisodeLog(
            tmp_path / f"p{p}.jsonl",
            json.loads((tmp_path / f"p{p}.jsonl").read_text().splitlines()[0])["run"],
        ).rows.values()
    ]
    merged, ids, _ = episodes.episodes_from_rows(rows)
    assert ids == whole.scenario_ids
    for k in whole.episodes:
        assert merged[k].tobytes() == whole.episodes[k].tobytes(), k
    assert evaluation.aggregate(merged, merged["intention"]) == evaluation.aggregate(
        whole.episodes, whole.episodes["intention"]
    )


def test_iter_scenarios_decodes_only_the_kept_records(
    monkeypatch, womd_example_path, womd_scenario_path
):
    calls = []
    real = io.load_womd_bytes
    monkeypatch.setattr(
        io,
        "load_womd_bytes",
        lambda *a, **k: calls.append(k["record"]) or real(*a, **k),
    )
    glob = str(womd_example_path.parent / "motion_data_one_*.tfrecord")
    assert womd_scenario_path.parent == womd_example_path.parent
    got = list(cli.iter_scenarios(glob, None, indexed=True, keep=lambda i: i == 1))
    assert [i for i, _ in got] == [1] and len(calls) == 1
    sid = got[0][1].scenario_id
    from waymax_lite import datatypes

    assert datatypes.decode_scenario_id(sid) == "637f20cafde22ff8"


def test_the_cli_writes_episode_logs_and_resumes(tmp_path, capsys):
    out = tmp_path / "res.json"
    argv = ["eval", "--data", "synthetic-val", "--num", "3", "--policies", "stationary"]
    argv += ["--batch-size", "2", "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    log = tmp_path / "res.episodes" / "stationary-idm.jsonl"
    assert len(log.read_text().splitlines()) == 1 + 3
    first = json.loads(out.read_text())["runs"][0]
    assert cli.main([*argv, "--resume"]) == 0
    second = json.loads(out.read_text())["runs"][0]
    assert second["summary"] == first["summary"]
    assert second["per_scenario"] == first["per_scenario"]
    assert second["scenario_steps_per_s"] == 0  # nothing was rolled out again
