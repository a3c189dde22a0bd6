"""Closed-loop fine-tuning: batch mixing, the rollout it trains on, resume equality."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from carplan_jax import checkpointing, config, evaluation, policy
from carplan_jax.training import finetune as ft
from carplan_jax.training import relabel as rl
from waymax_lite import synthetic


def _base(steps, b=4):
    for s in range(steps):
        yield {"x": np.full((b, 2), float(s)), "y": np.zeros(b, np.int32)}


def test_mixed_batches_replace_a_share_by_pool_samples_as_a_function_of_the_step():
    pool = {"x": -np.arange(10.0)[:, None] * np.ones((1, 2)), "y": np.arange(10) + 100}
    a = list(ft.mixed_batches(_base(6), pool, 0.5, 0, seed=3))
    b = list(ft.mixed_batches(_base(6), pool, 0.5, 0, seed=3))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x["x"], y["x"])
    first = a[2]
    np.testing.assert_array_equal(first["x"][:2], 2.0)  # kept from the base batch
    assert np.all(first["y"][2:] >= 100)  # two pool samples
    np.testing.assert_array_equal(first["x"][2:, 0], 100 - first["y"][2:])
    # A run resumed at step 2 sees the same batches from there on.
    resumed = list(ft.mixed_batches(_base(6), pool, 0.5, 2, seed=3))
    np.testing.assert_array_equal(resumed[0]["y"][2:], a[2]["y"][2:])
    # Other steps draw other pool samples; share 0 or no pool leaves the base.
    assert any(not np.array_equal(a[0]["y"], x["y"]) for x in a[1:])
    plain = next(ft.mixed_batches(_base(1), pool, 0.0, 0, seed=3))
    np.testing.assert_array_equal(plain["y"], 0)
    tiny_pool = {"x": np.ones((1, 2)), "y": np.array([7])}
    full = next(ft.mixed_batches(_base(1), tiny_pool, 1.0, 0, seed=0))
    np.testing.assert_array_equal(full["y"], 7)  # drawn with replacement


def test_finetune_config_is_checked():
    assert ft.FinetuneConfig(rounds=3, steps_per_round=7).num_steps == 21
    with pytest.raises(ValueError, match="share"):
        ft.FinetuneConfig(share=1.5)
    with pytest.raises(ValueError, match="rounds"):
        ft.FinetuneConfig(rounds=0)


def test_round_scenes_skip_what_the_generator_rejects(monkeypatch):
    from waymax_lite import synthetic  # noqa: PLC0415

    def fake(split, index):
        assert split == "synthetic-train"
        if index == 12:
            raise synthetic.GenerationError(f"scenario {index}: sdc left the map")
        return (f"scene{index}", None)

    monkeypatch.setattr(synthetic, "generate_scenario", fake)
    fcfg = ft.FinetuneConfig(scenes_per_round=4, first_scene=10)
    assert ft.round_scenes(fcfg, 0) == (10, ["scene10", "scene11", "scene13"])
    # The next round starts where this one's range ends: no scene twice.
    assert ft.round_scenes(fcfg, 1) == (14, [f"scene{i}" for i in range(14, 18)])


def test_the_rollout_fine_tuning_trains_on_is_the_evaluations(tiny_cfg):
    params = policy.init(jax.random.key(1), tiny_cfg)
    scenes = [
        synthetic.generate_scenario("synthetic-train", 30_000 + i)[0] for i in range(2)
    ]
    # Reactive agents: the mode in which the sim agents respond to the policy.
    _, stats = rl.visited_samples(params, tiny_cfg, scenes, agents="idm", batch_size=2)
    res = evaluation.evaluate_carplan(
        params, tiny_cfg, scenes, agents="idm", batch_size=2, progress=False
    )
    for key in ("OR", "CR", "PR", "AR[95:75]"):
        np.testing.assert_array_equal(
            stats[f"episode/{key}"], np.asarray(res.episodes[key]), err_msg=key
        )


_TINY_RUN = [
    "train.closed_loop_every=0",
    "train.eval_every=0",
    "train.eval_size=0",
    "train.log_every=1",
]


def _settings():
    return ft.FinetuneConfig(
        rounds=2,
        steps_per_round=2,
        scenes_per_round=2,
        rollout_batch=2,
        relabel=rl.RelabelConfig(
            first_step=12, last_step=20, stride=8, max_offset_m=50.0
        ),
    )


@pytest.mark.slow
def test_finetune_runs_rounds_and_a_killed_run_resumes_to_the_same_params(
    tmp_path, tiny_cfg, monkeypatch
):
    source = tmp_path / "source"
    params = policy.init_train(jax.random.key(0), tiny_cfg)
    checkpointing.export_policy(params, source, config.to_dict(tiny_cfg))
    sets = [*_TINY_RUN, f"train.cache_dir={tmp_path / 'cache'}"]

    straight = tmp_path / "straight"
    summary = ft.finetune(source, straight, _settings(), sets, progress=False)
    assert summary["step"] == 4
    written = json.loads((straight / "train_summary.json").read_text())
    assert written["step"] == 4 and written["rounds"] == summary["rounds"]
    rounds = json.loads((straight / "rounds.json").read_text())
    assert sorted(rounds) == ["0", "1"] and rounds["1"]["step"] == 2
    assert rounds["0"]["idm"]["kept"] >= 1
    assert not list((straight / "pools").iterdir())  # finished rounds' pools go
    assert (straight / "policy" / "params").is_dir()

    # The same run killed when it starts round 1 (after round 0's steps), then
    # started again: it resumes and ends with the same parameters.
    killed = tmp_path / "killed"
    collect = ft._collect

    def kill_at_round_1(p, cfg, fcfg, round_no):
        if round_no == 1:
            raise KeyboardInterrupt
        return collect(p, cfg, fcfg, round_no)

    monkeypatch.setattr(ft, "_collect", kill_at_round_1)
    with pytest.raises(KeyboardInterrupt):
        ft.finetune(source, killed, _settings(), sets, progress=False)
    monkeypatch.setattr(ft, "_collect", collect)
    again = ft.finetune(source, killed, _settings(), sets, progress=False)
    assert again["step"] == 4
    a, _ = checkpointing.load_policy(straight / "policy")
    b, _ = checkpointing.load_policy(killed / "policy")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Fine-tuning moved the parameters away from the source.
    src, _ = checkpointing.load_policy(source)
    assert any(
        not np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(src), strict=True)
    )
    # Resuming with other settings is refused, naming what differs.
    with pytest.raises(ValueError, match="finetune"):
        ft.finetune(
            source, killed, ft.FinetuneConfig(rounds=3, steps_per_round=2), sets
        )


def test_an_export_starts_with_its_policy_and_its_whole_saved_recipe(
    tmp_path, tiny_cfg
):
    cfg = config.override(
        tiny_cfg, ["train.train_samples=123", "optim.learning_rate=0.01"]
    )
    params = policy.init_train(jax.random.key(2), cfg)
    checkpointing.export_policy(params, tmp_path / "export", config.to_dict(cfg))
    got, saved = ft._starting_params(tmp_path / "export")
    assert saved.train.train_samples == 123 and saved.optim.learning_rate == 0.01
    assert set(got) == {"policy", "predictor"}  # an export has no DispHead
    for a, b in zip(
        jax.tree.leaves(got["policy"]), jax.tree.leaves(params["policy"]), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    # The DispHead starts fresh, the policy is the export's.
    init = ft._init_params_fn(str(tmp_path / "export"), saved)(None)
    assert set(init) == set(params)
    np.testing.assert_array_equal(
        jax.tree.leaves(init["policy"])[0], jax.tree.leaves(params["policy"])[0]
    )


def test_the_run_config_lowers_the_rate_and_drops_a_missing_dispheads_loss(tiny_cfg):
    base = config.override(tiny_cfg, ["model.use_dpe=true"])
    fcfg = ft.FinetuneConfig(rounds=3, steps_per_round=10)
    cfg = ft.run_config(base, fcfg, has_disp_head=False)
    assert cfg.loss.w_disp == 0 and cfg.train.num_steps == 30
    assert cfg.optim.learning_rate == 0.0002 and cfg.optim.warmup_steps == 100
    assert (
        ft.run_config(base, fcfg, ["loss.w_disp=0.5"], has_disp_head=False).loss.w_disp
        == 0.5
    )
    assert ft.run_config(base, fcfg).loss.w_disp == base.loss.w_disp
    no_dpe = config.override(tiny_cfg, ["model.use_dpe=false"])
    assert (
        ft.run_config(no_dpe, fcfg, has_disp_head=False).loss.w_disp == base.loss.w_disp
    )
