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
import pathlib
from collections.abc import Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import (
    baselines,
    checkpointing,
    features,
    policy,
    postprocess,
    reference_lines,
    types,
    xla_options,
)
from carplan_jax import config as _config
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


def load_checkpoint(
    path: str | pathlib.Path, predictor: bool = False
) -> tuple[Any, _config.ExperimentConfig]:
    """Loads policy params and config from a policy export or a training workdir.

    Accepts `runs/x/policy` (an `export_policy` directory) or `runs/x` (uses its
    `policy/` export). With `predictor`, returns `{'policy': ...,
    'predictor': ... | None}` (the prediction head, None when the export has
    none), which `carplan_actor` / `evaluate_carplan` accept.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if (path / "policy").is_dir():
        path = path / "policy"
    params, cfg_dict = checkpointing.load_policy(path)
    if predictor:
        params = {"policy": params, "predictor": checkpointing.load_predictor(path)}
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


# ----------------------------------------------------------------------------
# Closed-loop validation on synthetic-dev during training.

DEV_SPLIT = "synthetic-dev"


@struct.dataclass
class DevSet:
    """Batched dev scenarios `[N, ...]` and their host-built actor inputs."""

    states: datatypes.SimulatorState
    inputs: ScenarioInputs
    intention: np.ndarray  # [N] int32


def dev_scenarios(
    config: _config.ExperimentConfig,
    num: int,
    *,
    cache_dir: str | None = "",
    synthetic_config: Any = None,
) -> DevSet:
    """The first `num` `synthetic-dev` scenes with reference lines and polylines.

    Built once, then read from the cache (keyed by the generator and feature
    code, the synthetic and feature configs and `num`), so a validation is only
    the rollout. `synthetic-val` / `synthetic-test` are never touched.
    """
    import os  # noqa: PLC0415
    import pickle  # noqa: PLC0415

    from carplan_jax import data  # noqa: PLC0415
    from waymax_lite import synthetic  # noqa: PLC0415

    key = {
        "split": DEV_SPLIT,
        "n": int(num),
        "code": data.code_fingerprint(),
        "synthetic": repr(synthetic_config),
        "features": dataclasses.asdict(config.features),
    }
    path = None
    if cache_dir is not None:
        path = data._cache_path(cache_dir, "dev", key)[: -len(".npz")] + ".pkl"
        if os.path.exists(path):
            try:
                with open(path, "rb") as f:
                    return pickle.load(f)
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError):
                pass  # unreadable cache: rebuild
    cfg = synthetic.SyntheticConfig() if synthetic_config is None else synthetic_config
    states, inputs, intent = [], [], []
    for k in range(num):
        state = jax.tree.map(
            np.asarray, synthetic.generate_scenario(DEV_SPLIT, k, cfg)[0]
        )
        states.append(state)
        inputs.append(jax.tree.map(np.asarray, scenario_inputs(state, config)))
        intent.append(_intention(state))
    stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *xs)  # noqa: E731
    dev = DevSet(
        states=stack(states), inputs=stack(inputs), intention=np.asarray(intent)
    )
    if path is not None:
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "wb") as f:
            pickle.dump(dev, f)
        os.replace(tmp, path)
    return dev


def _intention(state: datatypes.SimulatorState) -> int:
    from waymax_lite import evaluation  # noqa: PLC0415

    log = state.log_trajectory
    sdc = int(np.argmax(np.asarray(state.object_metadata.is_sdc)))
    xy = np.stack([np.asarray(log.x[sdc]), np.asarray(log.y[sdc])], -1)
    return int(
        evaluation.intention_class(
            xy, np.asarray(log.yaw[sdc]), np.asarray(log.valid[sdc])
        )
    )


# Ranks checkpoints: AR[95:75] first, lower OR breaks ties (OR <= 100, and AR
# over N <= 1000 scenes moves in steps of >= 0.02, so 1e-5 * OR never reorders).
SELECT_KEY = "dev/select"


class ClosedLoopValidator:
    """`validator(policy_params) -> {'dev/AR[95:75]', 'dev/OR', ...}` (host floats).

    One jitted `vmap(rollout)` of the CarPLAN actor over fixed-size batches of
    the dev set (the last batch padded and masked); compiled on first call.
    """

    def __init__(
        self,
        config: _config.ExperimentConfig,
        dev: DevSet,
        *,
        batch_size: int = 16,
        agents: str = "idm",
    ):
        self.dev = dev
        self.n = int(dev.intention.shape[0])
        self.batch_size = max(1, min(batch_size, self.n))
        cfg = rollout.RolloutConfig(agents=agents)
        self._fn = rollout.make_batched_rollout(
            carplan_actor(config),
            cfg,
            params_in_axes=(None, 0),
            compiler_options=xla_options.compiler_options(config.train.fast_compile),
        )

    def __call__(self, policy_params: Any) -> dict[str, float]:
        from waymax_lite import evaluation  # noqa: PLC0415

        bs, parts = self.batch_size, []
        params = jax.tree.map(jnp.asarray, policy_params)
        for lo in range(0, self.n, bs):
            idx = np.minimum(np.arange(lo, lo + bs), self.n - 1)
            take = lambda x, idx=idx: np.asarray(x)[idx]  # noqa: E731
            states = jax.tree.map(take, self.dev.states)
            inputs = jax.tree.map(take, self.dev.inputs)
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(
                jnp.asarray(idx)
            )
            m = self._fn((params, inputs), states, keys).metrics
            real = min(bs, self.n - lo)
            parts.append(
                jax.tree.map(
                    lambda x, r=real: np.asarray(x)[:r],
                    (m.overlap, m.offroad, m.progress, m.valid),
                )
            )
        ov, off, prog, valid = (np.concatenate(p) for p in zip(*parts, strict=True))
        ep = evaluation.episode_results(ov, off, prog, valid)
        agg = evaluation.aggregate(
            {k: np.asarray(v) for k, v in ep.items()}, self.dev.intention
        )
        out = {
            f"dev/{k}": float(agg[k])
            for k in ("AR[95:75]", "OR", "CR", "PR", "mAR[95:75]")
        }
        out[SELECT_KEY] = out["dev/AR[95:75]"] - 1e-5 * out["dev/OR"]
        return out


def make_closed_loop_validator(
    config: _config.ExperimentConfig,
    num_scenes: int,
    *,
    batch_size: int = 16,
    agents: str = "idm",
    cache_dir: str | None = "",
) -> ClosedLoopValidator:
    """`dev_scenarios` + `ClosedLoopValidator` (what training calls)."""
    dev = dev_scenarios(config, num_scenes, cache_dir=cache_dir)
    return ClosedLoopValidator(config, dev, batch_size=batch_size, agents=agents)


# ----------------------------------------------------------------------------
# Failure breakdown of a CarPLAN evaluation.

PLAN_CHECK_STEPS = 30  # the tracked plan's first 3 s are checked against the road


def _first(flags: np.ndarray) -> int | None:
    idx = np.flatnonzero(flags)
    return int(idx[0]) if idx.size else None


@functools.lru_cache(maxsize=4)
def _plan_offroad_fn(steps: int):
    from waymax_lite import geometry, metrics  # noqa: PLC0415

    def fn(xy, yaw, length, width, roadgraph):
        box = jnp.concatenate(
            [
                xy[:steps],
                jnp.broadcast_to(length, (steps, 1)),
                jnp.broadcast_to(width, (steps, 1)),
                yaw[:steps, None],
            ],
            -1,
        )
        corners = geometry.box_corners(box)  # (steps, 4, 2)
        off, has_edges = metrics._corners_offroad(
            corners, jnp.zeros((steps,)), roadgraph
        )
        return off & has_edges

    return jax.jit(fn)


def failure_breakdown(
    params: Any,
    config: _config.ExperimentConfig,
    scenarios: list[datatypes.SimulatorState],
    result: runner.EvalResult,
    *,
    agents: str = "idm",
    replan_every: int = 1,
    batch_size: int = 16,
    post_process: postprocess.PostProcessConfig | None = None,
) -> list[dict[str, Any]]:
    """Per failed episode (offroad or collision) of `result`, what went wrong.

    The failed scenarios are rolled out again (the rollout is deterministic)
    recording the actor state, and at the onset (the first offroad or overlap
    step) we read: the SDC's speed and the logged expert's speed, whether the
    plan being tracked at that step itself leaves the road within its first 3 s
    (its poses with the SDC's box against the road edges, the offroad metric's
    test), and whether the selected candidate's reference line was on-route.

    Returns:
      One dict per failed episode: `index`, `scenario_id`, `offroad_step`,
      `overlap_step` (simulation step t, None if it did not happen), `onset_step`,
      `speed`, `log_speed` [m/s], `plan_offroad` (bool), `plan_offroad_s` (time
      ahead of the first off-road plan pose, None when on the road), `on_route`.
    """
    ep = result.episodes
    failed = [i for i in range(len(scenarios)) if ep["OR"][i] > 0 or ep["CR"][i] > 0]
    if not failed:
        return []
    actor = carplan_actor(config, replan_every, post_process=post_process)
    cfg = rollout.RolloutConfig(agents=agents, record_actor_state=True)
    fn = rollout.make_batched_rollout(actor, cfg, params_in_axes=(None, 0))
    params = jax.tree.map(jnp.asarray, params)
    edges = post_process is not None
    plan_off = _plan_offroad_fn(PLAN_CHECK_STEPS)
    t0 = datatypes.CURRENT_INDEX
    out_rows = []
    for lo in range(0, len(failed), batch_size):
        chunk = failed[lo : lo + batch_size]
        ids = chunk + [chunk[-1]] * (batch_size - len(chunk))
        host = [jax.tree.map(np.asarray, scenarios[i]) for i in ids]
        states = jax.tree.map(lambda *xs: np.stack(xs), *host)
        inputs = [
            jax.tree.map(np.asarray, scenario_inputs(h, config, road_edges=edges))
            for h in host
        ]
        inputs = jax.tree.map(lambda *xs: np.stack(xs), *inputs)
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(
            jnp.asarray(ids)
        )
        out = jax.tree.map(np.asarray, fn((params, inputs), states, keys))
        m, acts = out.metrics, out.actor_states
        for b, i in enumerate(chunk):
            valid = m.valid[b]
            off_s = _first((m.offroad[b] > 0) & valid)
            ov_s = _first((m.overlap[b] > 0) & valid)
            onset = min(s for s in (off_s, ov_s) if s is not None)
            t = t0 + onset
            sdc = int(np.argmax(host[b].object_metadata.is_sdc))
            sim = out.final_state.sim_trajectory
            log = host[b].log_trajectory
            speed = float(np.hypot(sim.vel_x[b, sdc, t], sim.vel_y[b, sdc, t]))
            log_speed = float(np.hypot(log.vel_x[sdc, t], log.vel_y[sdc, t]))
            length, width = log.length[sdc, t0], log.width[sdc, t0]
            poses_off = np.asarray(
                plan_off(
                    acts.plan.xy[b, onset],
                    acts.plan.yaw[b, onset],
                    length,
                    width,
                    host[b].roadgraph_points,
                )
            )
            first_off = _first(poses_off)
            out_rows.append(
                {
                    "index": int(i),
                    "scenario_id": result.scenario_ids[i],
                    "offroad_step": None if off_s is None else t0 + off_s,
                    "overlap_step": None if ov_s is None else t0 + ov_s,
                    "onset_step": t,
                    "speed": round(speed, 3),
                    "log_speed": round(log_speed, 3),
                    "plan_offroad": first_off is not None,
                    "plan_offroad_s": None
                    if first_off is None
                    else round((first_off + 1) * datatypes.DT, 1),
                    "on_route": bool(acts.extra["on_route"][b, onset]),
                }
            )
    return out_rows


def failure_table(rows: list[dict[str, Any]], num_episodes: int, title: str) -> str:
    """A markdown summary of `failure_breakdown` rows (offroad / collision)."""
    lines = [
        f"\n### Failure breakdown: {title}\n",
        "| Failure | Episodes | % of all | median onset step | median speed "
        "[m/s] | median speed / log | tracked plan leaves road (3 s) | selected "
        "line on-route |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups = {
        "offroad": [r for r in rows if r["offroad_step"] is not None],
        "collision": [r for r in rows if r["overlap_step"] is not None],
        "any": rows,
    }
    for name, rs in groups.items():
        if not rs:
            lines.append(f"| {name} | 0 | 0.0 | - | - | - | - | - |")
            continue
        onset = np.median([r["onset_step"] for r in rs])
        speed = np.median([r["speed"] for r in rs])
        ratio = np.median([r["speed"] / max(r["log_speed"], 0.1) for r in rs])
        plan = 100.0 * np.mean([r["plan_offroad"] for r in rs])
        route = 100.0 * np.mean([r["on_route"] for r in rs])
        lines.append(
            f"| {name} | {len(rs)} | {100.0 * len(rs) / max(num_episodes, 1):.1f} "
            f"| {onset:.0f} | {speed:.2f} | {ratio:.2f} | {plan:.1f} % "
            f"| {route:.1f} % |"
        )
    return "\n".join(lines) + "\n"
