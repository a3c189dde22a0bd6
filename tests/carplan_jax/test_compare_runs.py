"""`carplan compare-runs`: trained runs evaluated once per agents mode and
tabulated against a reference with paired intervals."""

import json
import pathlib

import numpy as np
import pytest

from carplan_jax import evaluation
from carplan_jax.cli import commands
from carplan_jax.studies import cell_eval, compare_runs
from waymax_lite import runner

# Per-scene AR[95:75] of each fake run (4 scenes); OR / CR on the last scene.
_AR = {
    "ref": [0.5, 0.6, 0.7, 0.8],
    "better": [0.7, 0.8, 0.9, 1.0],
    "same": [0.5, 0.6, 0.7, 0.8],
}


def _run(path: pathlib.Path, log: list[dict] | None = None) -> pathlib.Path:
    (path / "policy_best").mkdir(parents=True)
    if log is not None:
        path.joinpath("log.jsonl").write_text(
            "".join(json.dumps(e) + "\n" for e in log)
        )
    return path


@pytest.fixture
def fake_eval(monkeypatch):
    calls = []

    def load(path, **kw):
        return pathlib.Path(path).parent.name, None

    def evaluate(params, cfg, scenarios, *, agents, post_process=None, **kw):
        calls.append((params, agents, post_process is not None))
        bonus = 0.05 if post_process is not None else 0.0
        ar = np.asarray(_AR.get(params, _AR["ref"])) + bonus
        n = len(ar)
        episodes = {
            "AR[95:75]": ar,
            "OR": np.eye(n)[-1] * (params == "ref"),
            "CR": np.zeros(n),
            "PR": ar,
            "CLS": ar,
        }
        return runner.EvalResult(
            summary={k: 100.0 * float(np.mean(v)) for k, v in episodes.items()},
            episodes=episodes,
            scenario_ids=[f"s{i}" for i in range(n)],
            protocol={},
            seconds=2.0,
            scenario_steps=n,
        )

    monkeypatch.setattr(evaluation, "load_checkpoint", load)
    monkeypatch.setattr(evaluation, "evaluate_carplan", evaluate)
    monkeypatch.setattr(
        "waymax_lite.cli.iter_scenarios", lambda data, num: [object()] * 4
    )
    return calls


def test_runs_are_compared_with_the_reference_and_evaluated_once(tmp_path, fake_eval):
    log = [
        {"event": "val", "step": 100, "dev/AR[95:75]": 90.0, "val/ade": 3.0},
        {"event": "val", "step": 200, "dev/AR[95:75]": 95.0, "val/ade": 2.5},
        {"event": "val", "step": 300, "dev/AR[95:75]": 93.0, "val/ade": 2.0},
    ]
    ref_log = [{"event": "val", "step": 5000, "dev/AR[95:75]": 93.0}]
    runs = {
        "ref": _run(tmp_path / "runs" / "ref", ref_log),
        "better": _run(tmp_path / "runs" / "better", log),
        "same": _run(tmp_path / "runs" / "same"),
    }
    out = tmp_path / "results" / "cmp"
    kw = dict(title="T", agents=("idm",), post_process="both", plots=True)
    summary = compare_runs.compare_runs(runs, out, progress=False, **kw)
    assert [(p, pp) for p, _, pp in fake_eval] == [
        (name, pp) for name in runs for pp in (False, True)
    ]
    rows = summary["modes"]["idm"]
    assert "delta" not in rows["ref"]
    d = rows["better"]["delta"]["AR[95:75]"]
    assert (d["diff"], d["lo"], d["hi"]) == pytest.approx((20.0, 20.0, 20.0))
    assert rows["same"]["delta"]["AR[95:75]"]["diff"] == pytest.approx(0.0)
    assert rows["better"]["delta"]["OR"]["diff"] == pytest.approx(-25.0)
    pp = summary["modes"]["idm_pp"]
    assert pp["ref"]["AR[95:75]"]["mean"] == pytest.approx(70.0)
    # The open-loop figures are the dev-selected step's (200, not the last).
    assert summary["open_loop"]["better"]["val/ade"]["mean"] == pytest.approx(2.5)
    md = (out / "table.md").read_text()
    assert md.startswith("# Comparison: T")
    assert "## reactive, with post-processing" in md
    assert "| better | 1 | 85.00 | +20.00 [+20.00, +20.00]" in md
    for name in ("forest_idm.png", "forest_idm_pp.png", "dev_curves.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    curves_md = (out / "dev_curves.md").read_text()
    assert "**95.00" in curves_md
    # The reference's own training steps are a level, not a curve beside them.
    assert "ref: AR" not in curves_md and "5000 |" not in curves_md
    assert "ref: dev AR[95:75] 93.00 at its selected step 5000" in curves_md
    # Each run's results and records are kept beside the table.
    assert (out / "better" / "eval_idm_pp.json").exists()
    assert (out / "better" / "log.jsonl").exists()
    assert json.loads((out / "table.json").read_text())["modes"]["idm"]["same"]
    # A second call reads the results files: nothing is evaluated again.
    again = compare_runs.compare_runs(runs, out, progress=False, **kw)
    assert len(fake_eval) == 6
    assert json.dumps(again["modes"]) == json.dumps(summary["modes"])


def test_a_run_beside_the_results_folder_is_not_copied(tmp_path, fake_eval):
    results = tmp_path / "docs" / "results"
    cell = _run(results / "study" / "baseline" / "seed0")
    new = _run(tmp_path / "runs" / "ft")
    out = results / "cmp"
    compare_runs.compare_runs(
        {"imitation": cell, "fine-tuned": new},
        out,
        title="T",
        agents=("log",),
        post_process="off",
        progress=False,
    )
    assert (cell / "eval_log.json").exists()
    assert not (out / "imitation").exists()
    assert (out / "fine_tuned" / "eval_log.json").exists()


def test_bad_requests_are_refused(tmp_path, fake_eval):
    a = _run(tmp_path / "a")
    with pytest.raises(ValueError, match="reference 'x'"):
        compare_runs.compare_runs({"a": a}, tmp_path / "o", title="T", reference="x")
    with pytest.raises(ValueError, match="policy_best"):
        compare_runs.compare_runs(
            {"a": a, "b": tmp_path / "nothing"}, tmp_path / "o", title="T"
        )
    with pytest.raises(ValueError, match="post_process"):
        compare_runs.compare_runs({"a": a}, tmp_path / "o", title="T", post_process="x")
    with pytest.raises(ValueError, match="given twice"):
        compare_runs.parse_runs(["a=x", "a=y"])
    with pytest.raises(ValueError, match="NAME=DIR"):
        compare_runs.parse_runs(["a"])
    assert fake_eval == []


def test_runs_on_other_scenes_cannot_be_paired(tmp_path, fake_eval):
    a, b = _run(tmp_path / "ref"), _run(tmp_path / "better")
    kw = dict(title="T", agents=("idm",), post_process="off", progress=False)
    compare_runs.compare_runs({"ref": a}, tmp_path / "o", **kw)
    payload = json.loads((a / "eval_idm.json").read_text())
    payload["runs"][0]["per_scenario"]["scenario_id"][0] = "elsewhere"
    (a / "eval_idm.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="other scenes"):
        compare_runs.compare_runs({"ref": a, "better": b}, tmp_path / "o", **kw)


def test_the_command_line_prints_the_table(tmp_path, fake_eval, capsys):
    a, b = _run(tmp_path / "ref"), _run(tmp_path / "better")
    rc = commands.main(
        [
            "compare-runs",
            "--run",
            f"ref={a}",
            "--run",
            f"better={b}",
            "--out",
            str(tmp_path / "o"),
            "--title",
            "CLI",
            "--agents",
            "log",
            "--post-process",
            "off",
            "--quiet",
        ]
    )
    assert rc == 0
    assert "# Comparison: CLI" in capsys.readouterr().out
    assert (
        commands.main(["compare-runs", "--run", "x", "--out", "o", "--title", "T"]) == 2
    )


def test_eval_modes_name_the_post_processed_files():
    assert cell_eval.eval_modes(("idm", "log"), "both") == [
        ("idm", "idm", False),
        ("idm_pp", "idm", True),
        ("log", "log", False),
        ("log_pp", "log", True),
    ]
    assert cell_eval.eval_modes(("log",), "on") == [("log_pp", "log", True)]


def _per_scene(ar, off, col):
    n = len(ar)
    ids = [f"s{i}" for i in range(n)]
    per = {"scenario_id": ids, "AR[95:75]": ar, "OR": off, "CR": col}
    return {"runs": [{"per_scenario": per}]}


def test_fixed_scenes_are_the_reference_failures_the_run_drives():
    ref = _per_scene([0.2, 0.9, 0.0, 0.5, 0.1], [1, 0, 0, 1, 0], [0, 0, 1, 0, 1])
    new = _per_scene([0.8, 1.0, 0.9, 0.6, 0.9], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1])
    # Scene 1 never failed, 3 and 4 still fail; 2 gains most.
    assert compare_runs.fixed_scenes(ref, new, 5) == [2, 0]
    assert compare_runs.fixed_scenes(ref, new, 1) == [2]
    assert compare_runs.fixed_scenes(ref, ref, 5) == []
    other = _per_scene([0.1] * 4, [0] * 4, [0] * 4)
    with pytest.raises(ValueError, match="other scenes"):
        compare_runs.fixed_scenes(ref, other, 5)


def test_gifs_show_both_runs_on_the_scenes_the_run_fixes(
    tmp_path, fake_eval, monkeypatch
):
    rendered = []

    def render(params, cfg, state, path, agents="idm", **kw):
        rendered.append((params, agents, path.name))
        path.write_bytes(b"GIF89a")
        return path

    monkeypatch.setattr(evaluation, "render_episode_gif", render)
    runs = {"ref": _run(tmp_path / "ref"), "better": _run(tmp_path / "better")}
    out = tmp_path / "o"
    summary = compare_runs.compare_runs(
        runs,
        out,
        title="T",
        agents=("idm",),
        post_process="off",
        progress=False,
        gifs=2,
    )
    # The reference goes off-road on the last scene only; "better" drives it.
    assert rendered == [
        ("ref", "idm", "s3_ref.gif"),
        ("better", "idm", "s3_better.gif"),
    ]
    (entry,) = summary["gifs"]
    assert entry["scenario_id"] == "s3" and entry["run"] == "better"
    assert (out / entry["files"]["better"]).read_bytes() == b"GIF89a"
    assert json.loads((out / "table.json").read_text())["gifs"] == summary["gifs"]
    kw = dict(title="T", agents=("idm",), post_process="off", progress=False)
    again = compare_runs.compare_runs(runs, out, gifs=2, **kw)
    assert len(rendered) == 2 and again["gifs"] == summary["gifs"]  # kept
