"""Closed-loop validation on synthetic-dev during training (checkpoint selection)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import config as _config
from carplan_jax.evaluation.closed_loop import (
    ScenarioInputs,
    carplan_actor,
    scenario_inputs,
)
from carplan_jax.training import xla_options
from waymax_lite import datatypes, rollout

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
        path = data.cache_path(cache_dir, "dev", key)[: -len(".npz")] + ".pkl"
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
