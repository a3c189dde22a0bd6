"""CarPLAN inside the closed loop: actor under jit/vmap/scan, batched == single,
the `carplan eval` and `demo` commands on tiny settings."""

import json

import chex
import jax
import numpy as np
import pytest

from carplan_jax import checkpointing, evaluation, policy
from carplan_jax import config as _config
from carplan_jax.cli import commands as cli
from carplan_jax.evaluation import postprocess
from waymax_lite import cli as wl_cli
from waymax_lite import datatypes, results, rollout, synthetic

SYN = synthetic.SyntheticConfig()


@pytest.fixture(scope="module")
def syn_scenes():
    return [synthetic.generate_scenario("synthetic-val", k, SYN)[0] for k in range(2)]


@pytest.fixture(scope="module")
def tiny():
    cfg = _config.load_config("tiny")
    return cfg, policy.init(jax.random.key(0), cfg)


def test_actor_in_scan_batched_equals_single(syn_scenes, tiny):
    cfg, params = tiny
    actor = evaluation.carplan_actor(cfg, replan_every=1)
    rcfg = rollout.RolloutConfig(agents="idm", record_actor_state=True)
    inputs = [evaluation.scenario_inputs(s, cfg) for s in syn_scenes]
    batched_inputs = jax.tree.map(lambda *x: np.stack(x), *inputs)
    fn = rollout.make_batched_rollout(actor, rcfg, params_in_axes=(None, 0))
    keys = jax.random.split(jax.random.key(1), 2)
    out = fn((params, batched_inputs), datatypes.stack_states(syn_scenes), keys)
    assert out.metrics.progress.shape == (2, 80)
    assert np.isfinite(np.asarray(out.actor_states.plan.xy)).all()
    assert out.actor_states.extra["experts"].shape[:2] == (2, 80)
    # Exactly top-k experts are recorded per MoE layer for the chosen query.
    k = cfg.model.num_routed_active
    np.testing.assert_array_equal(out.actor_states.extra["experts"].sum(-1), k)
    single = jax.jit(lambda s, p, r: rollout.rollout(s, actor, rcfg, p, r))(
        syn_scenes[1], (params, inputs[1]), keys[1]
    )
    chex.assert_trees_all_close(
        jax.tree.map(lambda x: x[1], out.metrics), single.metrics, atol=1e-4
    )


def test_pp_set_overrides_post_processing_settings(tmp_path, tiny, capsys):
    (on,) = cli._post_process_modes(
        "on", ["consistency_weight=0.3", "max_plan_accel=2.4", "weights=[5,5,4]"]
    )
    assert (on.consistency_weight, on.max_plan_accel, on.weights) == (
        0.3,
        2.4,
        (5, 5, 4),
    )
    assert cli._post_process_modes("both", [])[1] == postprocess.PostProcessConfig()
    cfg, params = tiny
    export = checkpointing.export_policy(
        params, tmp_path / "policy", _config.to_dict(cfg)
    )
    args = ["eval", "--checkpoint", str(export), "--num", "1", "--baselines="]
    rc = cli.main([*args, "--post-process", "on", "--pp-set", "top_m=3", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--pp-set" in err and "top_m" in err and "top_n" in err


def test_eval_command_writes_results_and_gif(tmp_path, tiny, capsys):
    cfg, params = tiny
    # A run directory with both exports: eval reads `policy/` and says so.
    run = tmp_path / "run"
    checkpointing.export_policy(params, run / "policy", _config.to_dict(cfg))
    checkpointing.export_policy(params, run / "policy_best", _config.to_dict(cfg))
    out = tmp_path / "eval"
    rc = cli.main(
        [
            "eval",
            "--checkpoint",
            str(run),
            "--data",
            "synthetic-val",
            "--num",
            "2",
            "--baselines",
            "stationary",
            "--batch-size",
            "2",
            "--gifs",
            "1",
            "--label",
            "tiny CarPLAN",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    captured = capsys.readouterr()
    text = captured.out
    assert f"evaluating {run / 'policy'} (the run's last step)" in captured.err
    assert f"the dev-selected checkpoint is {run / 'policy_best'}" in captured.err
    assert "| tiny CarPLAN (reactive) |" in text and "| stationary (reactive) |" in text
    payload = json.loads((out / "results.json").read_text())
    records = payload["runs"]
    assert [r["name"] for r in records] == ["stationary", "tiny CarPLAN"]
    assert len(records[1]["per_scenario"]["scenario_id"]) == 2
    assert isinstance(records[1]["extra"]["failures"], list)
    md = (out / "results.md").read_text()
    assert md.startswith("| Model | mAR[95:75] | AR[95:75] | OR | CR | PR |")
    assert "Protocol: compat=latentdriver" in md and "Failure breakdown" in md
    assert list(out.glob("*.gif"))
    # `waymax-lite eval` on the same scenes writes the same schema: the same
    # top-level keys, record keys and per-scenario keys.
    wl_out = tmp_path / "wl" / "results.json"
    wl_args = ["eval", "--data", "synthetic-val", "--num", "2", "--quiet"]
    wl_args += ["--policies", "stationary", "--batch-size", "2", "--out", str(wl_out)]
    assert wl_cli.main(wl_args) == 0
    wl = json.loads(wl_out.read_text())
    assert wl["schema"] == payload["schema"] == results.SCHEMA
    assert list(wl) == list(payload) == list(results.TOP_LEVEL_KEYS)
    assert (wl["command"], payload["command"]) == ("waymax-lite eval", "carplan eval")
    for record in records + wl["runs"]:
        assert list(record) == list(results.RECORD_KEYS)
    assert list(wl["runs"][0]["per_scenario"]) == list(records[0]["per_scenario"])
    # Same scenes, policy and protocol: the same per-scenario results.
    for key in ("name", "label", "agents", "protocol", "summary", "per_scenario"):
        assert wl["runs"][0][key] == records[0][key], key
    assert results.read_results(out / "results.json") == payload


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        evaluation.load_checkpoint(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(checkpointing.CheckpointError):
        evaluation.load_checkpoint(tmp_path / "empty")


def test_demo_on_tiny_checkpoint(tmp_path, tiny, monkeypatch, capsys):
    """The README's main job end to end on a tiny exported policy and 2 scenes."""
    cfg, params = tiny
    export = checkpointing.export_policy(
        params, tmp_path / "ckpt", _config.to_dict(cfg)
    )
    monkeypatch.setattr(cli, "SHIPPED_CHECKPOINT", export)
    out = tmp_path / "demo"
    rc = cli.main(
        ["demo", "--out", str(out), "--num", "2", "--batch-size", "2", "--quiet"]
    )
    assert rc == 0
    text = capsys.readouterr().out
    for row in ("log (reactive)", "idm_route (reactive)", "CarPLAN (reactive)"):
        assert f"| {row} |" in text
    assert (out / "eval" / "results.md").exists()
    assert list((out / "eval").glob("*.gif"))


def test_actor_without_moe_layers(syn_scenes):
    """The PLUTO-style baseline (no SSE/CMD) has zero MoE layers to record."""
    cfg = _config.override(
        _config.load_config("tiny"), ["model.use_sse=false", "model.use_dpe=false"]
    )
    params = policy.init(jax.random.key(0), cfg)
    actor = evaluation.carplan_actor(cfg)
    state = syn_scenes[0]
    inputs = evaluation.scenario_inputs(state, cfg)
    out = jax.jit(
        lambda s, p: actor.select_action(
            p, s, actor.init(jax.random.key(0), s), jax.random.key(1)
        )
    )(state, (params, inputs))
    assert out.actor_state.extra["experts"].shape == (0, cfg.model.num_experts)
    assert bool(out.is_controlled[state.object_metadata.sdc_index])


def test_synthetic_eval_scenes_are_generated_once_when_first_reached(monkeypatch):
    made = []
    real = synthetic.generate_scenario

    def counting(split, k, config=None):
        made.append((split, k))
        return real(split, k, config)

    monkeypatch.setattr(synthetic, "generate_scenario", counting)
    scenes = cli.Scenes("synthetic-val", 4)
    assert scenes.total == 4 and made == []  # nothing before the first run
    odd = list(scenes(lambda i: i % 2 == 1))
    assert [i for i, _ in odd] == [1, 3] and made == [
        ("synthetic-val", 1),
        ("synthetic-val", 3),
    ]
    every = list(scenes(lambda i: True))
    assert [i for i, _ in every] == [0, 1, 2, 3] and len(made) == 4
    assert every[1][1] is odd[0][1]  # kept, not generated again
    picked = scenes.pick([2])
    assert list(picked) == [2] and len(made) == 4
    np.testing.assert_array_equal(
        picked[2].log_trajectory.x, real("synthetic-val", 2)[0].log_trajectory.x
    )
