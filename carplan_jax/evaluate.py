"""Closed-loop evaluation of CarPLAN inside the jitted waymax_lite rollout.

The policy runs in the same XLA program as the simulator: every step of the
`lax.scan` builds features from the simulator state, plans, selects a trajectory
and tracks it with `waymax_lite.controller` (bicycle actions), with no host
round-trip. Per scenario the host computes, once, what is not a function of the
state at step t: the reference lines (`reference_lines.build_reference_lines`) and
the map polylines (`features.prepare_map_polylines`).

Public:
  carplan_actor(config, replan_every) -> Actor       (params = (policy, per_scenario))
  scenario_inputs(state, config) -> ScenarioInputs   (host, once per scenario)
  load_checkpoint(path) -> (policy params, ExperimentConfig)
  evaluate_carplan(params, config, scenarios, ...) -> runner.EvalResult
  evaluate_baseline(name, scenarios, ...) -> runner.EvalResult
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
from collections.abc import Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import baselines, checkpointing, features, policy, reference_lines
from carplan_jax import config as _config
from waymax_lite import controller, datatypes, rollout, runner

BASELINES = ("log", "expert", "constant_velocity", "stationary", "idm_route")


@struct.dataclass
class ScenarioInputs:
    """Per-scenario constants of the CarPLAN actor (host-computed once)."""

    reference_lines: datatypes.Paths
    map_polylines: Any


@functools.lru_cache(maxsize=8)
def _jitted_map_polylines(feature_config):
    return jax.jit(lambda s: features.prepare_map_polylines(s, feature_config))


def scenario_inputs(
    state: datatypes.SimulatorState, config: _config.ExperimentConfig
) -> ScenarioInputs:
    """Reference lines and map polylines of one unbatched scenario."""
    lines = reference_lines.build_reference_lines(state, config.features)
    polylines = _jitted_map_polylines(config.features)(state)
    return ScenarioInputs(
        reference_lines=lines, map_polylines=jax.tree.map(np.asarray, polylines)
    )


def reference_lines_only(config: _config.ExperimentConfig):
    """Per-scenario params of the rule-based baseline: `state -> Paths`."""
    return lambda state: reference_lines.build_reference_lines(state, config.features)


def carplan_actor(
    config: _config.ExperimentConfig,
    replan_every: int = 1,
    controller_config: controller.ControllerConfig = controller.ControllerConfig(),
):
    """CarPLAN as an SDC actor for `waymax_lite.rollout`.

    Its params are `(policy_params, ScenarioInputs)`. The actor state records the
    last plan (global frame), the chosen expert ids of each MoE layer for the
    selected query, and the selected candidate's score.
    """
    horizon = config.model.num_future

    def plan_fn(params, state, rng):
        del rng
        policy_params, inputs = params
        feats = features.build_features(
            state,
            inputs.reference_lines,
            config.features,
            map_polylines=inputs.map_polylines,
        )
        out = policy.plan(policy_params, feats, config)
        traj = policy.select(out)  # (T, 5) AV frame
        glob = policy.to_global(traj, state)
        r, k = out.logits.shape
        best = jnp.argmax(out.logits.reshape(r * k))
        selected = out.router_selected.reshape(
            out.router_selected.shape[0], r * k, out.router_selected.shape[-1]
        )  # (L, R*K, E); L = 0 without SSE
        extra = {
            "experts": selected[:, best],  # (L, E) bool
            "score": jax.nn.softmax(out.logits.reshape(r * k))[best],
        }
        plan = controller.Plan(
            xy=glob[:horizon, :2], yaw=glob[:horizon, 2], valid=jnp.asarray(True)
        )
        return plan, extra

    extra_init = {
        "experts": jnp.zeros(
            (config.model.num_moe_layers, config.model.num_experts), bool
        ),
        "score": jnp.zeros((), jnp.float32),
    }
    return controller.planning_actor(
        plan_fn,
        horizon,
        replan_every=replan_every,
        config=controller_config,
        name="carplan",
        extra_init=extra_init,
    )


def load_checkpoint(path: str | pathlib.Path) -> tuple[Any, _config.ExperimentConfig]:
    """Loads policy params and config from a policy export or a training workdir.

    Accepts `runs/x/policy` (an `export_policy` directory) or `runs/x` (uses its
    `policy/` export).
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if (path / "policy").is_dir():
        path = path / "policy"
    params, cfg_dict = checkpointing.load_policy(path)
    return params, config_from_dict(cfg_dict)


def config_from_dict(data: dict[str, Any]) -> _config.ExperimentConfig:
    """Rebuilds the experiment config, ignoring sections it does not know."""
    # optim/train sections are training-only and may hold fields the base
    # ExperimentConfig sections lack; evaluation needs model/features/loss only.
    keep = ("model", "features", "loss")
    known = {f.name for f in dataclasses.fields(_config.ExperimentConfig)}
    return _config.from_dict(
        {k: v for k, v in data.items() if k in known and k in keep}
    )


def evaluate_carplan(
    params: Any,
    config: _config.ExperimentConfig,
    scenarios: Iterable[datatypes.SimulatorState],
    *,
    agents: str = "idm",
    replan_every: int = 1,
    batch_size: int = 16,
    progress: bool = True,
    total: int | None = None,
    record: bool = False,
    description: str = "carplan",
) -> runner.EvalResult:
    """Closed-loop CarPLAN over scenarios (`jit(vmap(rollout))` per batch)."""
    actor = carplan_actor(config, replan_every)
    cfg = rollout.RolloutConfig(agents=agents, record_actor_state=record)
    params = jax.tree.map(jnp.asarray, params)
    return runner.evaluate_policy(
        scenarios,
        actor,
        cfg,
        params=params,
        batch_size=batch_size,
        progress=progress,
        total=total,
        description=description,
        scenario_params_fn=lambda s: scenario_inputs(s, config),
    )


def evaluate_baseline(
    name: str,
    scenarios: Iterable[datatypes.SimulatorState],
    *,
    config: _config.ExperimentConfig | None = None,
    agents: str = "idm",
    batch_size: int = 32,
    progress: bool = True,
    total: int | None = None,
) -> runner.EvalResult:
    """A baseline SDC policy in the same harness (see `BASELINES`)."""
    cfg = rollout.RolloutConfig(agents=agents)
    if name == "idm_route":
        config = config or _config.load_config("cpu")
        return runner.evaluate_policy(
            scenarios,
            baselines.idm_route_actor(),
            cfg,
            batch_size=batch_size,
            progress=progress,
            total=total,
            description=f"{name}/{agents}",
            scenario_params_fn=reference_lines_only(config),
        )
    if name not in runner.BUILTIN_POLICIES:
        raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
    return runner.evaluate_policy(
        scenarios,
        runner.builtin_sdc_actor(name),
        cfg,
        batch_size=batch_size,
        progress=progress,
        total=total,
        description=f"{name}/{agents}",
    )


def result_record(name: str, agents: str, result: runner.EvalResult) -> dict:
    """A JSON-friendly record of one evaluation run."""
    from waymax_lite import evaluation

    return {
        "name": name,
        "agents": agents,
        "protocol": result.protocol,
        "summary": evaluation.to_json(result.summary),
        "num_scenarios": len(result.scenario_ids),
        "seconds": round(result.seconds, 2),
        "scenario_steps_per_s": round(
            result.scenario_steps / max(result.seconds, 1e-9), 1
        ),
        "per_scenario": {
            "scenario_id": result.scenario_ids,
            **{k: np.asarray(v).tolist() for k, v in result.episodes.items()},
        },
    }


def write_results(records: list[dict], table: str, out_dir: pathlib.Path) -> None:
    """Writes `results.json` and `results.md` into `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(records, indent=2))
    (out_dir / "results.md").write_text(table)
