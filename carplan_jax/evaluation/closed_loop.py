"""CarPLAN inside the jitted waymax_lite rollout: the actor and the evaluation harness.

The policy runs in the same XLA program as the simulator: every step of the
`lax.scan` builds features from the simulator state, plans, selects a trajectory
and tracks it with `waymax_lite.controller` (bicycle actions), with no host
round-trip. Per scenario the host computes, once, what is not a function of the
state at step t: the reference lines (`features.build_reference_lines`) and the
map polylines (`features.prepare_map_polylines`).

Public:
  carplan_actor(config, replan_every) -> Actor       (params = (policy, per_scenario))
  scenario_inputs(state, config) -> ScenarioInputs   (host, once per scenario)
  evaluate_carplan(params, config, scenarios, ...) -> runner.EvalResult
  evaluate_baseline(name, scenarios, ...) -> runner.EvalResult
  log_plan_actor() -> Actor                          (the logged future as the plan)
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import config as _config
from carplan_jax import features, policy, types
from carplan_jax.evaluation import baselines, postprocess
from carplan_jax.features import reference_lines
from waymax_lite import controller, datatypes, metrics, rollout, runner, simulator

BASELINES = (
    "log",
    "log_plan",
    "expert",
    "constant_velocity",
    "stationary",
    "idm_route",
)


@struct.dataclass
class ScenarioInputs:
    """Per-scenario constants of the CarPLAN actor (host-computed once)."""

    reference_lines: datatypes.Paths
    map_polylines: Any
    # Road edges near the logged path, for the post-processing (None without).
    road_edges: Any = None


@functools.lru_cache(maxsize=8)
def _jitted_map_polylines(feature_config):
    return jax.jit(lambda s: features.prepare_map_polylines(s, feature_config))


@functools.lru_cache(maxsize=2)
def _jitted_road_edges():
    return jax.jit(lambda s: metrics.prefilter_road_edges(simulator.reset(s)))


def scenario_inputs(
    state: datatypes.SimulatorState,
    config: _config.ExperimentConfig,
    road_edges: bool = False,
) -> ScenarioInputs:
    """Reference lines and map polylines (and, with `road_edges`, the road edges
    near the logged path that post-processing checks) of one unbatched scenario."""
    lines = reference_lines.build_reference_lines(state, config.features)
    polylines = _jitted_map_polylines(config.features)(state)
    edges = None
    if road_edges:
        edges = jax.tree.map(np.asarray, _jitted_road_edges()(state))
    return ScenarioInputs(
        reference_lines=lines,
        map_polylines=jax.tree.map(np.asarray, polylines),
        road_edges=edges,
    )


def reference_lines_only(config: _config.ExperimentConfig):
    """Per-scenario params of the rule-based baseline: `state -> Paths`."""
    return lambda state: reference_lines.build_reference_lines(state, config.features)


def select_candidate(
    out: types.PlannerOutput,
    feats: types.Features,
    state: datatypes.SimulatorState,
    inputs: ScenarioInputs,
    post_process: postprocess.PostProcessConfig,
    controller_config: controller.ControllerConfig = controller.ControllerConfig(),
    previous: controller.Plan | None = None,
    previous_age: jax.Array | int = 0,
    agent_forecast: jax.Array | None = None,
):
    """The post-processed choice among one scenario's `R x K` candidates.

    Candidates (and, with `post_process.snap_to_reference`, their snapped
    proposals) go to the global frame and through `postprocess.select_plan`.
    `inputs.road_edges` must be set. `agent_forecast`: optional
    `policy.forecast_agents` output `(N_a, T, 5)` (AV frame) for `feats`'
    agents; without it the other objects move at constant velocity.

    Returns:
      `select_plan`'s `(plan (T, 5) global, index into R*K, scores, terms)`.
    """
    r, k = out.logits.shape
    flat = out.trajectories.reshape((r * k,) + out.trajectories.shape[-2:])
    proposals = None
    if post_process.snap_to_reference:
        snap = jax.vmap(
            jax.vmap(
                lambda tr, pos, ok: postprocess.snap_to_reference(
                    tr, pos, ok, post_process.snap_blend_s
                ),
                in_axes=(0, None, None),
            )
        )(out.trajectories, feats.ref_pos, feats.ref_valid)
        proposals = policy.to_global(snap.reshape(flat.shape), state)
    return postprocess.select_plan(
        policy.to_global(flat, state),
        out.logits.reshape(r * k),
        state,
        inputs.road_edges,
        inputs.reference_lines,
        post_process,
        controller_config,
        proposals,
        previous=previous,
        previous_age=previous_age,
        # Only the simulated horizon of the forecast is used.
        forecast=None
        if agent_forecast is None
        else (
            feats.agent_index,
            policy.to_global(agent_forecast[:, : post_process.horizon], state),
        ),
    )


def split_params(params: Any) -> tuple[Any, Any | None]:
    """`(policy_params, predictor_params | None)` of either the policy params or
    `{'policy': ..., 'predictor': ...}` (the layout `load_checkpoint(...,
    predictor=True)` returns and `carplan_actor` accepts)."""
    if isinstance(params, dict) and "policy" in params:
        return params["policy"], params.get("predictor") or None
    return params, None


def carplan_actor(
    config: _config.ExperimentConfig,
    replan_every: int = 1,
    controller_config: controller.ControllerConfig = controller.ControllerConfig(),
    post_process: postprocess.PostProcessConfig | None = None,
):
    """CarPLAN as an SDC actor for `waymax_lite.rollout`.

    Its params are `(policy_params, ScenarioInputs)`; `policy_params` may be
    `{'policy': ..., 'predictor': ...}` (`load_checkpoint(..., predictor=True)`),
    and post-processing then forecasts the other agents with the prediction
    head (`PostProcessConfig.agent_forecast`). The actor state records the
    last plan (global frame), the chosen expert ids of each MoE layer for the
    selected query, and the selected candidate's score.

    With `post_process`, the plan is chosen among the top candidates by the
    hybrid rule + learned score (`postprocess.select_plan`); the
    `ScenarioInputs` must then carry `road_edges` (`scenario_inputs(...,
    road_edges=True)`).
    """
    horizon = config.model.num_future

    def plan_fn(params, state, rng, previous=None):
        del rng
        policy_params, inputs = params
        policy_params, predictor_params = split_params(policy_params)
        feats = features.build_features(
            state,
            inputs.reference_lines,
            config.features,
            map_polylines=inputs.map_polylines,
        )
        out, net_extras = policy.apply_net(policy_params, feats, config)
        r, k = out.logits.shape
        pp_extra = {}
        if post_process is None:
            traj = policy.select(out)  # (T, 5) AV frame
            glob = policy.to_global(traj, state)
            best = jnp.argmax(out.logits.reshape(r * k))
        else:
            if inputs.road_edges is None:
                raise ValueError(
                    "post-processing needs ScenarioInputs.road_edges: build the "
                    "inputs with scenario_inputs(state, config, road_edges=True)"
                )
            chosen_plan, best, final, terms = select_candidate(
                out,
                feats,
                state,
                inputs,
                post_process,
                controller_config,
                previous=None if previous is None else previous.plan,
                previous_age=0 if previous is None else previous.age,
                agent_forecast=None
                if predictor_params is None
                or post_process.agent_forecast != "predicted"
                else policy.forecast_agents(
                    predictor_params, net_extras, feats, config
                ),
            )
            fallback = policy.to_global(out.ref_free, state)
            glob = jnp.where(out.has_reference, chosen_plan, fallback)
            chosen = jnp.argmax(final)
            pp_extra = {
                # Rule score of the chosen candidate; candidates the rules pass.
                "pp_rule": terms["rule"][chosen],
                "pp_num_safe": jnp.sum(terms["rule"] > 0).astype(jnp.int32),
                # ... and those without an at-fault collision.
                "pp_num_no_collision": jnp.sum(terms["nac"] > 0).astype(jnp.int32),
            }
        selected = out.router_selected.reshape(
            out.router_selected.shape[0], r * k, out.router_selected.shape[-1]
        )  # (L, R*K, E); L = 0 without SSE
        extra = {
            "experts": selected[:, best],  # (L, E) bool
            "score": jax.nn.softmax(out.logits.reshape(r * k))[best],
            # The selected candidate's reference line is on the route.
            "on_route": feats.ref_on_route[best // k] & out.has_reference,
            **pp_extra,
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
        "on_route": jnp.zeros((), bool),
    }
    if post_process is not None:
        extra_init["pp_rule"] = jnp.zeros((), jnp.float32)
        extra_init["pp_num_safe"] = jnp.zeros((), jnp.int32)
        extra_init["pp_num_no_collision"] = jnp.zeros((), jnp.int32)
    return controller.planning_actor(
        plan_fn,
        horizon,
        replan_every=replan_every,
        config=controller_config,
        name="carplan",
        extra_init=extra_init,
        pass_previous=post_process is not None,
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
    post_process: postprocess.PostProcessConfig | None = None,
    **run_options: Any,
) -> runner.EvalResult:
    """Closed-loop CarPLAN over scenarios (`jit(vmap(rollout))` per batch);
    `post_process` turns on the hybrid rule-based candidate selection.

    `scenarios` and `run_options` (`episodes_path`, `identity`, the process
    layout) are those of `runner.evaluate_policy`."""
    actor = carplan_actor(config, replan_every, post_process=post_process)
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
        scenario_params_fn=lambda s: scenario_inputs(
            s, config, road_edges=post_process is not None
        ),
        **run_options,
    )


def evaluate_baseline(
    name: str,
    scenarios: Any,
    *,
    config: _config.ExperimentConfig | None = None,
    agents: str = "idm",
    batch_size: int = 32,
    progress: bool = True,
    total: int | None = None,
    **run_options: Any,
) -> runner.EvalResult:
    """A baseline SDC policy in the same harness (see `BASELINES`).

    `scenarios` and `run_options` (`episodes_path`, `identity`, the process
    layout) are those of `runner.evaluate_policy`.
    """
    cfg = rollout.RolloutConfig(agents=agents)
    params_fn = None
    if name == "log_plan":
        actor = log_plan_actor()
    elif name == "idm_route":
        actor = baselines.idm_route_actor()
        params_fn = reference_lines_only(config or _config.load_config("cpu"))
    elif name in runner.BUILTIN_POLICIES:
        actor = runner.builtin_sdc_actor(name)
    else:
        raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
    return runner.evaluate_policy(
        scenarios,
        actor,
        cfg,
        batch_size=batch_size,
        progress=progress,
        total=total,
        description=f"{name}/{agents}",
        scenario_params_fn=params_fn,
        **run_options,
    )


# ----------------------------------------------------------------------------
# The logged future as the plan: the ceiling of any planner on this controller.


def log_plan_actor(
    horizon: int = datatypes.NUM_FUTURE_STEPS,
    controller_config: controller.ControllerConfig = controller.ControllerConfig(),
):
    """The SDC's logged future fed as the plan through `planning_actor`.

    Same chain as CarPLAN (plan -> `controller.track` -> bicycle), replanning
    every step: what is lost here is lost to the controller, not the planner.
    Past the end of the log the last logged pose is held.
    """

    def plan_fn(params, state, rng):
        del params, rng
        sdc = jnp.argmax(state.object_metadata.is_sdc)
        log = state.log_trajectory
        n = log.x.shape[-1]
        t = jnp.clip(state.timestep + 1 + jnp.arange(horizon), 0, n - 1)
        xy = jnp.stack([log.x[sdc, t], log.y[sdc, t]], -1)
        plan = controller.Plan(
            xy=xy, yaw=log.yaw[sdc, t], valid=jnp.any(log.valid[sdc, t])
        )
        return plan, jnp.zeros((), jnp.float32)

    return controller.planning_actor(
        plan_fn,
        horizon,
        config=controller_config,
        name="log_plan",
        extra_init=jnp.zeros((), jnp.float32),
    )
