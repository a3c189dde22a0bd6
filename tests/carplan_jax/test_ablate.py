"""The ablation runner: paired bootstrap, seed statistics, the table, a tiny study."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from carplan_jax import config, evaluation, policy
from carplan_jax.studies import ablate
from carplan_jax.training import loop as train


def test_paired_bootstrap_known_differences():
    rng = np.random.default_rng(1)
    ref = rng.normal(50.0, 10.0, size=(3, 400))
    # Identical arms: zero difference; seeds that disagree still widen the
    # interval (each arm's seeds are resampled on their own) around 0.
    same = ablate.paired_bootstrap(ref, ref)
    assert same["diff"] == 0.0 and same["lo"] < 0.0 < same["hi"]
    flat = np.repeat(ref[:1], 3, axis=0)
    zero = ablate.paired_bootstrap(flat, flat)
    assert zero == pytest.approx({"diff": 0.0, "lo": 0.0, "hi": 0.0}, abs=1e-9)
    # The same shift on every scene and seed: the interval collapses onto it.
    shift = ablate.paired_bootstrap(flat + 2.0, flat)
    assert shift["diff"] == pytest.approx(2.0)
    assert shift["lo"] == pytest.approx(2.0) and shift["hi"] == pytest.approx(2.0)
    # Noisy +0.5 per scene: the interval holds 0.5 and excludes 0.
    noisy = ablate.paired_bootstrap(flat + rng.normal(0.5, 1.0, flat.shape), flat)
    assert noisy["lo"] < 0.5 < noisy["hi"] and noisy["lo"] > 0.0
    # Pairing matters: scene noise shared by both arms cancels.
    unpaired = ablate.paired_bootstrap(flat[:, rng.permutation(400)] + 0.5, flat)
    assert (noisy["hi"] - noisy["lo"]) < 0.5 * (unpaired["hi"] - unpaired["lo"])


def test_paired_bootstrap_widens_with_seed_spread():
    rng = np.random.default_rng(2)
    ref = np.repeat(rng.normal(50.0, 5.0, size=(1, 500)), 3, axis=0)
    # Same seed-mean (+1) either way; only one arm's seeds disagree strongly.
    agree = ablate.paired_bootstrap(ref + 1.0, ref)
    spread = ablate.paired_bootstrap(ref + np.array([[-5.0], [1.0], [7.0]]), ref)
    assert agree["diff"] == pytest.approx(spread["diff"])
    assert (spread["hi"] - spread["lo"]) > 5 * (agree["hi"] - agree["lo"] + 1e-9)
    assert spread["lo"] < 0.0 < spread["hi"]
    with pytest.raises(ValueError, match="scene counts"):
        ablate.paired_bootstrap(ref, ref[:, :10])


def _payload(ids, ar, off, col, name="x"):
    n = len(ids)
    per = {
        "scenario_id": list(ids),
        "AR[95:75]": list(ar),
        "OR": list(off),
        "CR": list(col),
        "PR": [1.0] * n,
        "CLS": list(ar),
    }
    summary = {
        "AR[95:75]": 100 * float(np.mean(ar)),
        "mAR[95:75]": 100 * float(np.mean(ar)),
        "OR": 100 * float(np.mean(off)),
        "CR": 100 * float(np.mean(col)),
        "PR": 100.0,
        "CLS": 100 * float(np.mean(ar)),
    }
    return {"runs": [{"name": name, "summary": summary, "per_scenario": per}]}


def test_summarize_seed_stats_deltas_and_table():
    ids = [f"s{i}" for i in range(4)]
    runs = {
        "Baseline": {
            0: {
                "eval": {"idm": _payload(ids, [1, 0, 0, 1], [0, 1, 1, 0], [0] * 4)},
                "open_loop": {"val/ade": 2.0, "val/fde": 5.0},
            },
            1: {
                "eval": {"idm": _payload(ids, [1, 1, 0, 0], [0, 0, 1, 1], [0] * 4)},
                "open_loop": {"val/ade": 4.0, "val/fde": 7.0},
            },
        },
        "CarPLAN": {
            0: {
                "eval": {"idm": _payload(ids, [1, 1, 1, 1], [0] * 4, [0] * 4)},
                "open_loop": {"val/ade": 1.0},
            },
            1: {
                "eval": {"idm": _payload(ids, [1, 1, 1, 0], [0, 0, 0, 1], [0] * 4)},
                "open_loop": {"val/ade": 1.0},
            },
        },
    }
    costs = {
        "CarPLAN": {
            "policy_params": 2_000_000,
            "gflops_per_plan": 0.5,
            "plans_per_s_b1": 40.0,
        }
    }
    out = ablate.summarize(runs, "Baseline", costs=costs)
    base, ours = out["modes"]["idm"]["Baseline"], out["modes"]["idm"]["CarPLAN"]
    assert base["AR[95:75]"]["mean"] == pytest.approx(50.0)
    assert base["AR[95:75]"]["std"] == pytest.approx(0.0)
    assert ours["AR[95:75]"]["mean"] == pytest.approx(87.5)
    assert ours["AR[95:75]"]["std"] == pytest.approx(np.std([100, 75], ddof=1))
    assert "delta" not in base
    assert ours["delta"]["AR[95:75]"]["diff"] == pytest.approx(37.5)
    assert ours["delta"]["OR"]["diff"] == pytest.approx(-37.5)
    assert out["open_loop"]["Baseline"]["val/ade"]["mean"] == pytest.approx(3.0)
    md = ablate.table_markdown(out, ablate.TABLES["A"], {"seeds": "0,1"})
    assert "| CarPLAN | 2 | 87.50 ± 17.68 | +37.50 [" in md
    assert "| Baseline | 2 | 50.00 ± 0.00 | ref. |" in md
    assert "2.000 M" in md and "CarPLAN vs Baseline (reactive)" in md
    # Runs on other scenes cannot be paired.
    runs["CarPLAN"][1]["eval"]["idm"] = _payload(
        ["a", "b", "c", "d"], [1] * 4, [0] * 4, [0] * 4
    )
    with pytest.raises(ValueError, match="other scenes"):
        ablate.summarize(runs, "Baseline")
    with pytest.raises(ValueError, match="no runs"):
        ablate.summarize({"CarPLAN": runs["CarPLAN"]}, "Baseline")


def test_tables_differ_only_in_their_switches():
    cfg = lambda sets: config.to_dict(config.load_config("cpu", list(sets)))  # noqa: E731
    for table in ablate.TABLES.values():
        ref = cfg(table.variants[table.reference])
        for name, sets in table.variants.items():
            diff = config.differences(ref, cfg(sets))
            assert all(k.startswith("model.") for k, _, _ in diff), (name, diff)
            assert (name == table.reference) == (not diff), (name, diff)
    with pytest.raises(ValueError, match="unknown table"):
        ablate.run_ablation("Z", "unused")


_TINY_STUDY = [
    "train.train_samples=0",
    "train.synthetic_pool=4",
    "train.closed_loop_every=0",
    "train.batch_size=4",
    "train.eval_size=0",
    "train.eval_every=0",
    "train.log_every=1",
]


def _study_kwargs(tmp_path: pathlib.Path) -> dict:
    return dict(
        config="tiny",
        overrides=[*_TINY_STUDY, f"train.cache_dir={tmp_path / 'cache'}"],
        seeds=(0,),
        variants=["CarPLAN"],
        steps=1,
        num=2,
        agents=("log",),
        post_process="off",
        batch_size=2,
        cost_seconds=0.0,
        progress=False,
    )


def test_cells_run_seed_by_seed(tmp_path, monkeypatch):
    calls = []

    def fake_train(cfg, workdir, progress=True):
        calls.append((bool(cfg.model.use_dpe), cfg.train.seed))
        workdir.mkdir(parents=True)
        return {"step": 1, "selected_step": 1, "wall_s": 1.0}

    monkeypatch.setattr(train, "train", fake_train)
    work = tmp_path / "study"
    for slug in ("baseline", "carplan"):
        (work / slug).mkdir(parents=True)
        (work / slug / "cost.json").write_text(json.dumps({"policy_params": 1}))
    kwargs = dict(_study_kwargs(tmp_path), agents=(), seeds=(0, 1))
    ablate.run_ablation("A", work, **kwargs)
    # Every variant at seed 0 before any at seed 1 (Baseline has no DPE).
    assert calls == [(False, 0), (True, 0), (False, 1), (True, 1)]
    ablate.run_ablation("A", work, **kwargs)  # finished cells are not retrained
    assert len(calls) == 4


def test_post_processed_evaluations_are_their_own_agents_modes(tmp_path, monkeypatch):
    from carplan_jax import checkpointing  # noqa: PLC0415
    from carplan_jax.evaluation import postprocess  # noqa: PLC0415
    from waymax_lite import runner  # noqa: PLC0415

    kwargs = dict(_study_kwargs(tmp_path), agents=("idm",), post_process="both")
    seen = []

    def fake_train(cfg, workdir, progress=True):
        params = policy.init_train(jax.random.key(0), cfg)
        saved = config.to_dict(cfg)
        checkpointing.export_policy(params, workdir / "policy_best", saved)
        return {"step": 1, "selected_step": 1, "wall_s": 1.0}

    def fake_eval(params, cfg, scenarios, *, agents, post_process=None, **kw):
        seen.append((agents, post_process))
        n = len(scenarios)
        # The post-processed policy progresses further on every scene.
        ar = np.full(n, 0.9 if post_process is not None else 0.5)
        episodes = {"AR[95:75]": ar, "OR": np.zeros(n), "CR": np.zeros(n)}
        episodes.update({"PR": ar, "CLS": ar})
        return runner.EvalResult(
            summary={k: 100.0 * float(np.mean(v)) for k, v in episodes.items()},
            episodes=episodes,
            scenario_ids=[f"s{i}" for i in range(n)],
            protocol={},
            seconds=1.0,
            scenario_steps=n,
        )

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(evaluation, "evaluate_carplan", fake_eval)
    work = tmp_path / "study"
    for slug in ("baseline", "carplan"):
        (work / slug).mkdir(parents=True)
        (work / slug / "cost.json").write_text(json.dumps({"policy_params": 1}))
    out = ablate.run_ablation("A", work, **kwargs)
    assert [a for a, _ in seen] == ["idm"] * 4
    assert [pp is None for _, pp in seen] == [True, False] * 2
    assert all(pp == postprocess.PostProcessConfig() for _, pp in seen[1::2])
    run = work / "carplan" / "seed0"
    assert json.loads((run / "eval_idm_pp.json").read_text())["meta"]["post_process"]
    assert sorted(out["modes"]) == ["idm", "idm_pp"]
    assert out["modes"]["idm_pp"]["CarPLAN"]["AR[95:75]"]["mean"] == pytest.approx(90)
    assert out["modes"]["idm"]["CarPLAN"]["AR[95:75]"]["mean"] == pytest.approx(50)
    md = (work / "table.md").read_text()
    assert "## reactive, with post-processing" in md
    with pytest.raises(ValueError, match="post_process"):
        ablate.run_ablation("A", work, **{**kwargs, "post_process": "yes"})


def _exported_run(path: pathlib.Path, cfg, *, done: bool = True) -> pathlib.Path:
    """A finished, exported `carplan train` run of `cfg` (real tiny params)."""
    from carplan_jax import checkpointing, policy  # noqa: PLC0415

    params = policy.init_train(jax.random.key(3), cfg)
    checkpointing.export_policy(params, path, config.to_dict(cfg))
    events = [
        {"step": 2, "event": "train", "steps_per_s": 0.5},
        {"step": 4, "event": "train", "steps_per_s": 1.0},
        {"step": 4, "event": "val", "val/ade": 1.5, "val/fde": 4.0},
    ]
    if done:
        events.append({"step": 4, "event": "done", "selected_step": 4})
    (path / "train_log.jsonl").write_text("\n".join(json.dumps(e) for e in events))
    return path


def test_an_adopted_run_is_used_as_the_cell_and_must_match_its_config(
    tmp_path, monkeypatch
):
    from carplan_jax import checkpointing  # noqa: PLC0415

    kwargs = dict(_study_kwargs(tmp_path), agents=(), variants=["CarPLAN"])
    sets = [*kwargs["overrides"], "train.num_steps=1"]
    cell = lambda name: config.load_config(  # noqa: E731
        "tiny", [*sets, *ablate.TABLES["A"].variants[name], "train.seed=0"]
    )
    src = _exported_run(tmp_path / "carplan_run", cell("CarPLAN"))
    (src / "eval").mkdir()  # a `carplan eval` output kept beside the export
    (src / "eval" / "results.json").write_text("{}")

    def boom(*a, **k):
        raise AssertionError("trained a cell that was adopted")

    monkeypatch.setattr(train, "train", boom)
    work = tmp_path / "study"
    # The Baseline cell has another model: adopting the run there is refused,
    # naming the keys, and leaves nothing behind.
    with pytest.raises(ValueError, match="model.use_dpe"):
        ablate.run_ablation(
            "A", work, adopt={("Baseline", 0): src}, **{**kwargs, "variants": []}
        )
    assert not (work / "baseline" / "seed0").exists()
    with pytest.raises(ValueError, match="not in this study"):
        ablate.run_ablation("A", work, adopt={("CarPLAN", 5): src}, **kwargs)
    # Baseline trains (stand-in: its summary exists), CarPLAN is adopted; the
    # cost figures are stand-ins too (they are not what this test is about).
    base = work / "baseline" / "seed0"
    base.mkdir(parents=True)
    (base / "train_summary.json").write_text(json.dumps({"step": 1, "wall_s": 2.0}))
    for slug in ("baseline", "carplan"):
        (work / slug).mkdir(exist_ok=True)
        (work / slug / "cost.json").write_text(json.dumps({"policy_params": 1}))
    out = ablate.run_ablation("A", work, adopt={("CarPLAN", 0): src}, **kwargs)
    run = work / "carplan" / "seed0"
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["step"] == 4 and summary["selected_step"] == 4
    assert summary["adopted_from"] == str(src.absolute())
    assert summary["wall_s"] == pytest.approx(2 / 0.5 + 2 / 1.0)
    assert out["open_loop"]["CarPLAN"]["val/ade"]["mean"] == pytest.approx(1.5)
    meta = out["meta"]
    assert (
        "CarPLAN/seed0 <- "
        in meta["adopted runs (trained before with the same config)"]
    )
    assert meta["CPU time"].startswith("train 0.00 h")
    got, _ = checkpointing.load_policy(run / "policy_best")
    want, _ = checkpointing.load_policy(src)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not (run / "policy_best" / "eval").exists()
    assert (src / "train_log.jsonl").exists()  # the source is left as it was
    # Unfinished runs (no `done` event) and malformed flags are refused.
    with pytest.raises(ValueError, match="exists already"):
        ablate.adopt_run(src, run, cell("CarPLAN"))
    half = _exported_run(tmp_path / "half", cell("CarPLAN"), done=False)
    with pytest.raises(ValueError, match="unfinished"):
        ablate.adopt_run(half, tmp_path / "cell", cell("CarPLAN"))
    # A run saved before the config gained a key is adopted by a cell with that
    # key's default (what the older code did), and refused by one without.
    old_cfg = config.override(cell("CarPLAN"), ["train.fast_compile=false"])
    old = _exported_run(tmp_path / "old", old_cfg)
    saved = json.loads((old / "config.json").read_text())
    del saved["train"]["fast_compile"]
    (old / "config.json").write_text(json.dumps(saved))
    ablate.adopt_run(old, tmp_path / "old_cell", old_cfg)
    assert (tmp_path / "old_cell" / "policy_best").is_dir()
    with pytest.raises(ValueError, match="train.fast_compile: run False != cell True"):
        ablate.adopt_run(old, tmp_path / "new_cell", cell("CarPLAN"))
    assert ablate.parse_adopt(["+DPE:2=runs/x"]) == {("+DPE", 2): "runs/x"}
    for bad in ("CarPLAN=runs/x", "CarPLAN:a=runs/x", "CarPLAN:0="):
        with pytest.raises(ValueError, match="VARIANT:SEED=DIR"):
            ablate.parse_adopt([bad])


@pytest.mark.slow
def test_tiny_study_trains_two_variants_writes_table_and_resumes(tmp_path, monkeypatch):
    work = tmp_path / "study"
    # The study itself in a child process with XLA's slow passes off (it only
    # compiles: two tiny train steps and two closed-loop rollouts).
    root = pathlib.Path(__file__).resolve().parents[2]
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_DISABLE_MOST_OPTIMIZATIONS="1")
    env["PYTHONPATH"] = f"{root}{os.pathsep}{env.get('PYTHONPATH', '')}"
    subprocess.run(
        [sys.executable, __file__, str(tmp_path)],
        env=env,
        cwd=root,
        check=True,
        timeout=1200,
    )
    out = json.loads((work / "table.json").read_text())
    rows = out["modes"]["log"]
    assert list(rows) == ["Baseline", "CarPLAN"]
    for name, slug in (("Baseline", "baseline"), ("CarPLAN", "carplan")):
        run = work / slug / "seed0"
        summary = json.loads((run / "train_summary.json").read_text())
        assert summary["step"] == 1 and summary["selected_step"] == 1
        assert (run / "policy_best").is_dir()
        payload = json.loads((run / "eval_log.json").read_text())
        assert payload["runs"][0]["num_scenarios"] == 2
        assert 0.0 <= rows[name]["AR[95:75]"]["mean"] <= 100.0
    assert "delta" in rows["CarPLAN"]
    assert (
        out["cost"]["CarPLAN"]["policy_params"]
        > out["cost"]["Baseline"]["policy_params"]
    )
    md = (work / "table.md").read_text()
    assert "| Baseline | 1 |" in md and "| CarPLAN | 1 |" in md

    # A second call recomputes nothing: training and evaluation are never re-run.
    def boom(*a, **k):
        raise AssertionError("recomputed a finished run")

    from carplan_jax.evaluation import cost

    monkeypatch.setattr(train, "train", boom)
    monkeypatch.setattr(evaluation, "evaluate_carplan", boom)
    monkeypatch.setattr(cost, "policy_cost", boom)
    again = ablate.run_ablation("A", work, **_study_kwargs(tmp_path))
    assert json.dumps(again["modes"], sort_keys=True) == json.dumps(
        out["modes"], sort_keys=True
    )


if __name__ == "__main__":
    base = pathlib.Path(sys.argv[1])
    ablate.run_ablation("A", base / "study", **_study_kwargs(base))
