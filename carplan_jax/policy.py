"""THE embedding boundary: pure functions over plain pytrees (no Flax objects).

  params = init(key, config)                      # policy params (encoder+decoder)
  out = plan(params, features, config)            # PlannerOutput (pytree struct)
  traj = select(out)                              # (..., T, 5) x, y, yaw, vx, vy
  traj = policy(params, state, reference_lines, config)  # state -> AV-frame plan
  out, extras = apply_net(params, features, config)     # + encoder tokens
  agents = forecast_agents(predictor_params, extras, features, config)
  params, config = load(path)                     # an export or a run directory

All work under `jax.jit`, `jax.vmap`, `jax.grad` and inside `lax.scan`; `config`
is a frozen (hashable) dataclass, so close over it or mark it static. `features`
and `state` may carry any leading batch dims. The training-only DispHead and
auxiliary predictor are not in the policy params (`init_train` adds them).
"""

from __future__ import annotations

import functools
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp

from carplan_jax import features as _features
from carplan_jax import types
from carplan_jax.config import ExperimentConfig, ModelConfig
from carplan_jax.config import serialize as _serialize
from carplan_jax.model import carplan as _carplan
from carplan_jax.model import disp_head as _disp_head
from waymax_lite import datatypes, geometry

Params = types.Params


def _model_config(config: ExperimentConfig | ModelConfig) -> ModelConfig:
    return config.model if isinstance(config, ExperimentConfig) else config


def _net(config: ExperimentConfig | ModelConfig) -> _carplan.CarPlanNet:
    return _carplan.CarPlanNet(_model_config(config))


def _vmap_leading(fn, nbatch: int):
    for _ in range(nbatch):
        fn = jax.vmap(fn)
    return fn


@functools.partial(jax.jit, static_argnums=1)
def init(key: jax.Array, config: ExperimentConfig) -> Params:
    """Policy params (scene encoder, decoder, fallback head) for `config`.

    Jitted (`config` static): Flax's init runs the whole forward pass, which op
    by op takes about a minute on CPU; compiled, it is cached like any program
    (and equals what `train` initialises, which runs it under `jit` too).
    """
    dummy = _features.dummy_features(config.features)
    return _net(config).init({"params": key}, dummy, True)["params"]


@functools.partial(jax.jit, static_argnums=1)
def init_train(key: jax.Array, config: ExperimentConfig) -> dict[str, Params]:
    """Training params: `{'policy', 'disp_head', 'predictor'}`.

    `disp_head` is `{}` unless `model.use_dpe`; `predictor` is `{}` unless
    `model.use_aux_prediction`. Only `params['policy']` is needed to plan.
    Jitted like `init`.
    """
    k_pol, k_disp, k_pred = jax.random.split(key, 3)
    cfg = config.model
    fc = config.features
    out: dict[str, Params] = {"policy": init(k_pol, config)}
    n_tok = 1 + fc.num_agents + fc.num_polylines
    scene = jnp.zeros((n_tok, cfg.dim))
    out["disp_head"] = (
        _disp_head.DispHead(cfg.dim, cfg.num_future).init(k_disp, scene)["params"]
        if cfg.use_dpe
        else {}
    )
    out["predictor"] = (
        _disp_head.AgentPredictor(cfg.dim, cfg.num_future).init(
            k_pred, scene[1 : 1 + fc.num_agents]
        )["params"]
        if cfg.use_aux_prediction
        else {}
    )
    return out


def apply_net(
    params: Params,
    features: types.Features,
    config: ExperimentConfig | ModelConfig,
    *,
    rng: jax.Array | None = None,
    deterministic: bool = True,
) -> tuple[types.PlannerOutput, types.TrainExtras]:
    """Runs the policy network on features with any leading batch dims.

    Args:
      params: policy params.
      features: `types.Features` with leading dims `(...)`.
      config: the experiment (or model) config.
      rng: dropout key, required when `deterministic=False` (split per sample).
      deterministic: False in training (dropout, drop path, state dropout).

    Returns:
      `(PlannerOutput, TrainExtras)` with leading dims `(...)`.
    """
    net = _net(config)
    batch = features.batch_shape
    if not deterministic and rng is None:
        raise ValueError("apply_net(deterministic=False) needs an rng")

    def one(f, key):
        rngs = None if deterministic else {"dropout": key}
        return net.apply({"params": params}, f, deterministic, rngs=rngs)

    if deterministic:
        return _vmap_leading(lambda f: one(f, None), len(batch))(features)
    n = 1
    for s in batch:
        n *= s
    keys = jax.random.split(rng, max(n, 1)).reshape(batch + rng.shape)
    return _vmap_leading(one, len(batch))(features, keys)


def plan(
    params: Params, features: types.Features, config: ExperimentConfig | ModelConfig
) -> types.PlannerOutput:
    """Candidate plans and scores (inference mode) for features `(...)`."""
    return apply_net(params, features, config)[0]


def forecast_agents(
    predictor_params: Params,
    extras: types.TrainExtras,
    features: types.Features,
    config: ExperimentConfig | ModelConfig,
) -> jax.Array:
    """The auxiliary head's forecast of the feature agents (PLUTO's prediction).

    Args:
      predictor_params: `init_train(...)['predictor']` (exported beside the
        policy, `checkpointing.load_predictor`).
      extras: `apply_net`'s second output (its encoder tokens), dims `(...)`.
      features: the features it ran on, dims `(...)`.

    Returns:
      `(..., N_a, T, 5)` (x, y, yaw, vel_x, vel_y) of each agent slot at steps
      t + 1 .. t + T, AV frame (padding slots hold garbage; see
      `features.agent_index`).
    """
    cfg = _model_config(config)
    n_a = features.agent_pos.shape[-3]
    raw = _disp_head.AgentPredictor(cfg.dim, cfg.num_future).apply(
        {"params": predictor_params}, extras.scene[..., 1 : 1 + n_a, :]
    )  # (..., N_a, T, 6) offsets from each agent's current position
    xy = raw[..., :2] + features.agent_pos[..., -1, None, :]
    yaw = jnp.arctan2(raw[..., 3], raw[..., 2])
    return jnp.concatenate([xy, yaw[..., None], raw[..., 4:6]], -1)


def select(output: types.PlannerOutput) -> jax.Array:
    """The plan to execute: the best-scored valid candidate, else the fallback.

    Returns:
      `(..., T, 5)` (x, y, yaw, vel_x, vel_y) in the AV frame.
    """
    r, k = output.logits.shape[-2:]
    flat = output.logits.reshape(output.logits.shape[:-2] + (r * k,))
    best = jnp.argmax(flat, -1)
    trajs = output.trajectories.reshape(
        output.trajectories.shape[:-4] + (r * k,) + output.trajectories.shape[-2:]
    )
    chosen = jnp.take_along_axis(trajs, best[..., None, None, None], -3)[..., 0, :, :]
    return jnp.where(output.has_reference[..., None, None], chosen, output.ref_free)


def to_global(trajectory: jax.Array, state: datatypes.SimulatorState) -> jax.Array:
    """AV-frame `(..., T, 5)` plans -> global frame at the state's current step."""

    def one(traj, st):
        sdc = st.object_metadata.sdc_index
        t = st.timestep
        tr = st.sim_trajectory
        origin = jnp.stack([tr.x[sdc, t], tr.y[sdc, t]])
        yaw = tr.yaw[sdc, t]
        xy = geometry.from_frame(traj[..., :2], origin, yaw)
        vel = geometry.rotate(traj[..., 3:5], yaw)
        head = geometry.wrap_angle(traj[..., 2] + yaw)
        return jnp.concatenate([xy, head[..., None], vel], -1)

    return _vmap_leading(one, len(state.shape))(trajectory, state)


def policy(
    params: Params,
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: ExperimentConfig,
    *,
    map_polylines: Any = None,
) -> jax.Array:
    """State -> the selected plan `(..., T, 5)` in the AV frame at `state.timestep`.

    Args:
      params: policy params from `init` (or training's `params['policy']`).
      state: a `SimulatorState` with leading dims `(...)`.
      reference_lines: `(..., P, Q)` lines from `reference_lines.build_reference_lines`.
      config: the experiment config.
      map_polylines: optional `features.prepare_map_polylines(state, ...)` (with the
        same leading dims), precomputed once per scenario to save time per step.
    """

    def feats(st, rl, mp):
        return _features.build_features(st, rl, config.features, map_polylines=mp)

    nb = len(state.shape)
    if map_polylines is None:
        f = _vmap_leading(lambda s, r: feats(s, r, None), nb)(state, reference_lines)
    else:
        f = _vmap_leading(feats, nb)(state, reference_lines, map_polylines)
    return select(plan(params, f, config))


def export_dir(path: str | os.PathLike) -> pathlib.Path:
    """The policy export of `path`: `path` itself, or `path/policy` of a run.

    Raises:
      FileNotFoundError: naming `path` when it does not exist.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if (path / "policy").is_dir():
        path = path / "policy"
    return path


def load(path: str | os.PathLike) -> tuple[Params, ExperimentConfig]:
    """Policy params and config of a policy export or a training run directory.

    `path` is an export (`carplan export`, a run's `policy/` or `policy_best/`,
    `checkpoints/carplan_cpu`) or a run's workdir (its final `policy/` export).
    The config is the one saved with the export (`config.json`), so the params'
    shapes always match it; its model, features and loss sections are kept.

    Returns:
      `(params, config)` for `plan(params, features, config)` and `policy`.

    Raises:
      FileNotFoundError: `path` does not exist.
      checkpointing.CheckpointError: `path` holds no readable export.
    """
    from carplan_jax import checkpointing  # noqa: PLC0415  (orbax, on first use)

    params, cfg_dict = checkpointing.load_policy(export_dir(path))
    return params, _serialize.from_saved(cfg_dict)
