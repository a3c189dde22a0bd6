import json

import numpy as np
import pytest

from waymax_lite import cli, results, runner


def test_eval_on_real_womd_file(womd_example_path, tmp_path, capsys):
    out = tmp_path / "res.json"
    rc = cli.main(
        [
            "eval",
            "--data",
            str(womd_example_path),
            "--policies",
            "log,stationary",
            "--agents",
            "log",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "| log (non-reactive) | 100.00 | 100.00 | 0.00 | 0.00 | 100.00 |" in text
    payload = json.loads(out.read_text())
    assert payload["schema"] == results.SCHEMA
    assert tuple(payload) == results.TOP_LEVEL_KEYS
    assert payload["command"] == "waymax-lite eval"
    runs = {r["name"]: r for r in payload["runs"]}
    assert all(tuple(r) == results.RECORD_KEYS for r in payload["runs"])
    assert runs["log"]["label"] == "log (non-reactive)"
    assert runs["log"]["per_scenario"]["scenario_id"] == ["a3bb37c25ce56418"]
    assert runs["log"]["per_scenario"]["CR"] == [0.0]
    assert runs["stationary"]["summary"]["PR"] < 20.0
    assert (tmp_path / "res.md").read_text().startswith("| Model")
    # Every results file says which protocol produced it.
    assert payload["compat"] == "latentdriver"
    assert runs["log"]["protocol"]["compat"] == "latentdriver"
    assert runs["log"]["protocol"]["idm_invalidate_on_end"] is True
    assert "Protocol: compat=latentdriver" in (tmp_path / "res.md").read_text()


def test_eval_rejects_unknown_policy(capsys):
    assert cli.main(["eval", "--policies", "teleport", "--quiet"]) == 2
    assert "unknown policy" in capsys.readouterr().out


def test_eval_reports_unreadable_data(tmp_path, capsys):
    rc = cli.main(
        [
            "eval",
            "--data",
            str(tmp_path / "nope-*.tfrecord"),
            "--quiet",
            "--policies",
            "log",
        ]
    )
    assert rc == 1
    assert "error" in capsys.readouterr().err


def test_render_png_of_synthetic_scene(tmp_path):
    out = tmp_path / "scene.png"
    assert (
        cli.main(
            ["render", "--data", "synthetic-val", "--index", "1", "--out", str(out)]
        )
        == 0
    )
    assert out.stat().st_size > 1000


def _fake_result(n=3, **extra_episodes):
    episodes = {
        "OR": np.zeros(n),
        "CR": np.array([0.0, 1.0, 0.0])[:n],
        "PR": np.full(n, 0.5),
        "AR[95:75]": np.array([1.0, 0.0, np.nan])[:n],
        "intention": np.arange(n, dtype=np.int32),
        **extra_episodes,
    }
    summary = {"mAR[95:75]": 50.0, "AR[95:75]": 33.3, "OR": 0.0, "CR": 33.3}
    summary["PR"] = 50.0
    return runner.EvalResult(
        episodes=episodes,
        summary=summary,
        scenario_ids=[f"s{i}" for i in range(n)],
        seconds=2.0,
        scenario_steps=n * 80,
        protocol={"compat": "waymax", "agents": "log"},
    )


def test_results_schema_passes_new_episode_and_summary_keys_through(tmp_path):
    """Extra `(N,)` episode arrays and summary keys (e.g. nuPlan CLS) need no
    schema change; listing a summary key in `extra_columns` adds a column."""
    res = _fake_result(CLS=np.array([0.9, 0.1, 0.5]))
    res.summary["CLS"] = 50.0
    record = results.run_record("log", "log", res, extra={"note": np.float32(1)})
    assert tuple(record) == results.RECORD_KEYS
    assert record["per_scenario"]["CLS"] == pytest.approx([0.9, 0.1, 0.5])
    assert record["per_scenario"]["AR[95:75]"][2] is None  # NaN -> null
    assert record["summary"]["CLS"] == 50.0
    assert record["scenario_steps_per_s"] == 120.0
    assert record["extra"] == {"note": 1.0}
    payload = results.results_payload([record], command="x", data="d", num=3)
    assert payload["compat"] == "waymax"  # the mode the runs share
    json_path, md_path = results.write_results(
        tmp_path / "r.json", payload, extra_columns=["CLS", "missing"]
    )
    assert results.read_results(json_path) == json.loads(json.dumps(payload))
    md = md_path.read_text().splitlines()
    assert md[0] == "| Model | mAR[95:75] | AR[95:75] | OR | CR | PR | CLS | missing |"
    assert md[2] == (
        "| log (non-reactive) | 50.00 | 33.30 | 0.00 | 33.30 | 50.00 | 50.00 | - |"
    )
    assert md[-1] == "Protocol: compat=waymax"
    plain = results.results_markdown(payload).splitlines()
    assert plain[0] == "| Model | mAR[95:75] | AR[95:75] | OR | CR | PR |"


def test_read_results_upgrades_the_old_layouts(tmp_path):
    old_wl = {
        "data": "synthetic-val",
        "num": 2,
        "compat": "latentdriver",
        "runs": [
            {
                "policy": "log",
                "agents": "idm",
                "compat": "latentdriver",
                "protocol": {"compat": "latentdriver"},
                "summary": {"PR": 100.0},
                "num_scenarios": 2,
                "seconds": 1.0,
                "scenario_steps_per_s": 160.0,
                "scenario_ids": ["a", "b"],
            }
        ],
    }
    old_cp = [
        {
            "name": "CarPLAN",
            "agents": "log",
            "protocol": {"compat": "latentdriver"},
            "summary": {"PR": 90.0},
            "num_scenarios": 1,
            "seconds": 1.0,
            "scenario_steps_per_s": 80.0,
            "per_scenario": {"scenario_id": ["a"], "OR": [0.0]},
            "failures": [],
        }
    ]
    for old, command in ((old_wl, "waymax-lite eval"), (old_cp, "carplan eval")):
        path = tmp_path / "old.json"
        path.write_text(json.dumps(old))
        new = results.read_results(path)
        assert tuple(new) == results.TOP_LEVEL_KEYS
        assert new["schema"] == results.SCHEMA and new["command"] == command
        assert new["compat"] == "latentdriver"
        assert all(tuple(r) == results.RECORD_KEYS for r in new["runs"])
    wl = results.upgrade_results(old_wl)["runs"][0]
    assert wl["name"] == "log" and wl["label"] == "log (reactive)"
    assert wl["per_scenario"] == {"scenario_id": ["a", "b"]}
    cp = results.upgrade_results(old_cp)["runs"][0]
    assert cp["extra"] == {"failures": []}
    assert cp["label"] == "CarPLAN (non-reactive)"
    with pytest.raises(ValueError, match="schema"):
        results.upgrade_results({"schema": "waymax_lite.results/v99", "runs": []})
    with pytest.raises(ValueError):
        results.upgrade_results({"something": 1})
