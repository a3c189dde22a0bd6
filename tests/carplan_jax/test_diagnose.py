"""The ablation diagnosis: probe, router statistics, per-class AR, a tiny cell."""

from __future__ import annotations

import json
import types as pytypes

import jax
import numpy as np
import pytest

from carplan_jax import checkpointing, config, policy
from carplan_jax.studies import diagnose, probes
from waymax_lite import evaluation, synthetic


def _targets(disp_agent, disp_map, valid_agent=None, valid_map=None):
    va = np.ones(disp_agent.shape[:-1], bool) if valid_agent is None else valid_agent
    vm = np.ones(disp_map.shape[:-1], bool) if valid_map is None else valid_map
    return pytypes.SimpleNamespace(
        disp_agent=disp_agent,
        disp_map=disp_map,
        disp_agent_valid=va,
        disp_map_valid=vm,
    )


def test_ridge_probe_recovers_a_linear_map_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6))
    w = rng.normal(size=(6, 8))
    y = (x @ w + 0.5).reshape(400, 4, 2)
    fit = probes.ridge_probe(x[:200], y[:200], x[200:], y[200:], l2=1e-8)
    assert fit["r2"] == pytest.approx(1.0, abs=1e-6)
    assert fit["error_m"] < 1e-4 and fit["rows"] == 200
    noise = rng.normal(size=(400, 4, 2))
    fit = probes.ridge_probe(x[:200], noise[:200], x[200:], noise[200:])
    assert fit["r2"] < 0.05
    # A constant offset per step is the train mean: R^2 0, not negative infinity.
    const = np.broadcast_to(np.arange(8.0).reshape(1, 4, 2), (400, 4, 2))
    fit = probes.ridge_probe(x[:200], const[:200], x[200:], const[200:])
    assert fit["error_m"] < 1e-6


def test_probe_displacement_reads_the_tokens_dispheads_input():
    rng = np.random.default_rng(1)
    b, na, nm, d, t = 40, 3, 5, 4, 4
    scene = rng.normal(size=(b, 1 + na + nm, d))
    # Agents' displacement is linear in [F_av ; F_j]; the map's is noise.
    w = rng.normal(size=(2 * d, 2 * t))
    pairs = np.concatenate(
        [np.broadcast_to(scene[:, :1], scene[:, 1:].shape), scene[:, 1:]], -1
    )
    disp = (pairs @ w).reshape(b, na + nm, t, 2)
    disp_map = rng.normal(size=(b, nm, t, 2))
    valid_agent = np.ones((b, na, t), bool)
    valid_agent[:, 0, -1] = False  # not valid at every step: not a probe row
    tg = _targets(disp[:, :na], disp_map, valid_agent)
    out = probes.probe_displacement(scene, tg, na, l2=1e-8)
    assert out["agents"]["r2"] == pytest.approx(1.0, abs=1e-6)
    assert out["agents"]["rows"] == (b - b // 2) * (na - 1)
    assert out["map"]["r2"] < 0.5


def test_displacement_error_per_kind_and_at_the_horizon():
    disp_agent = np.zeros((2, 1, 3, 2))
    disp_map = np.zeros((2, 2, 3, 2))
    pred = np.zeros((2, 3, 3, 2))
    pred[:, 0, :, 0] = 3.0  # agents off by 3 m everywhere
    pred[:, 1:, -1, 1] = 4.0  # map elements off by 4 m at the last step only
    valid_map = np.ones((2, 2, 3), bool)
    valid_map[1, 1] = False  # one map element never valid
    out = probes.displacement_error(
        pred, _targets(disp_agent, disp_map, None, valid_map), 1
    )
    assert out["agents"] == {"error_m": 3.0, "horizon_error_m": 3.0, "elements": 2}
    assert out["map"]["error_m"] == pytest.approx(4.0 / 3.0)
    assert out["map"]["horizon_error_m"] == 4.0 and out["map"]["elements"] == 3


def test_router_statistics_loads_dead_experts_and_class_information():
    b, r, k, e = 4, 2, 1, 3
    probs = np.zeros((b, 1, r, k, e))
    # Samples 0, 1 (class 'a') route to expert 0, samples 2, 3 ('b') to 1.
    probs[:2, ..., 0] = 1.0
    probs[2:, ..., 1] = 1.0
    selected = probs > 0.5
    valid = np.ones((b, r), bool)
    valid[3, 1] = False
    labels = {"layout": ["a", "a", "b", "b"], "intention": ["x"] * 4}
    (layer,) = probes.router_statistics(probs, selected, valid, labels)
    assert layer["load"] == pytest.approx([4 / 7, 3 / 7, 0.0])
    assert layer["dead"] == 1 and layer["top1_share"] == pytest.approx(4 / 7)
    assert layer["info/layout"] == pytest.approx(1.0)
    assert layer["info/intention"] == 0.0  # one class: nothing to tell
    assert layer["by_layout"] == {"a": [1.0, 0.0, 0.0], "b": [0.0, 1.0, 0.0]}
    # Routing independent of the class tells nothing about it.
    probs2 = np.zeros((b, 1, r, k, e))
    probs2[:, :, 0, :, 0] = 1.0
    probs2[:, :, 1, :, 2] = 1.0
    (layer,) = probes.router_statistics(
        probs2, probs2 > 0.5, np.ones((b, r), bool), labels
    )
    assert layer["info/layout"] == pytest.approx(0.0, abs=1e-12)


def test_scenario_layout_is_what_generation_reports():
    for split, index in (
        ("synthetic-dev", 0),
        ("synthetic-dev", 3),
        ("synthetic-val", 7),
    ):
        _, info = synthetic.generate_scenario(split, index)
        assert synthetic.scenario_layout(split, index) == info.layout
        sid = synthetic.scenario_id(split, index)
        assert synthetic.parse_scenario_id(sid) == (split, index)
    with pytest.raises(ValueError, match="not a synthetic scenario id"):
        synthetic.parse_scenario_id("womd-123")


def test_per_class_ar_groups_scenes_by_layout_and_intention():
    ids = [synthetic.scenario_id("synthetic-val", i) for i in range(12)]
    ar = np.linspace(0.0, 1.0, 12)
    intent = [i % 2 + 1 for i in range(12)]
    payload = {
        "runs": [
            {
                "per_scenario": {
                    "scenario_id": ids,
                    "AR[95:75]": ar.tolist(),
                    "intention": intent,
                }
            }
        ]
    }
    out = probes.per_class_ar(payload)
    layouts = np.array(
        [synthetic.scenario_layout("synthetic-val", i) for i in range(12)]
    )
    for name, row in out["layout"].items():
        assert row["n"] == (layouts == name).sum()
        assert row["AR"] == pytest.approx(100 * ar[layouts == name].mean())
    assert sum(r["n"] for r in out["layout"].values()) == 12
    straight = evaluation.INTENTION_CLASSES[1]
    assert out["intention"][straight]["AR"] == pytest.approx(100 * ar[::2].mean())
    assert set(out["intention"]) == {straight, evaluation.INTENTION_CLASSES[2]}


def test_a_tiny_cell_is_diagnosed_end_to_end(tmp_path, tiny_cfg):
    cfg = config.override(tiny_cfg, ["model.use_dpe=true", "model.use_sse=true"])
    params = policy.init_train(jax.random.key(0), cfg)
    batch, labels = diagnose._dev_samples(cfg, 4, cache_dir=None)
    scene, probs, selected, disp = diagnose._forward(params, cfg, batch, chunk=3)
    n_elems = scene.shape[1] - 1
    assert scene.shape[0] == 4 and disp.shape[:2] == (4, n_elems)
    assert probs.shape[1] == cfg.model.decoder_layers - 1
    # The exported policy alone (no DispHead): the probe and the router only.
    run = tmp_path / "carplan" / "seed0"
    checkpointing.export_policy(params, run / "policy_best", config.to_dict(cfg))
    ids = [synthetic.scenario_id("synthetic-val", i) for i in range(3)]
    eval_payload = {
        "runs": [
            {
                "per_scenario": {
                    "scenario_id": ids,
                    "AR[95:75]": [1, 0, 1],
                    "intention": [1] * 3,
                }
            }
        ]
    }
    (run / "eval_idm.json").write_text(json.dumps(eval_payload))
    cell = diagnose.diagnose_cell(run, batch, labels)
    assert isinstance(cell["dpe"], str) and "no kept training checkpoint" in cell["dpe"]
    assert len(cell["router"]) == cfg.model.decoder_layers - 1
    assert sum(cell["router"][0]["load"]) == pytest.approx(1.0)
    assert list(cell["per_class"]) == ["idm"]
    md = diagnose.diagnosis_markdown({"scenes": 4, "cells": {"CarPLAN": {"0": cell}}})
    assert "| CarPLAN | 1 |" in md and "by layout (reactive)" in md
