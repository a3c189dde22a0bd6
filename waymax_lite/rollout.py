"""Closed-loop rollout: one `lax.scan` over the simulation loop, and batched runs.

Per step (carry = state, actor state, rng):
  SDC actor and sim agents select their next poses -> merged update ->
  `simulator.step`. The SDC metrics (overlap, offroad, LatentDriver progression and
  route progression) are computed on every *pre-step* state, so an 80-step rollout
  from t = 10 scores t = 10..89 exactly as the LatentDriver protocol does; with
  `score_final_state=True` the final state t = 90 is scored too (upstream Waymax).

`rollout` works on one unbatched scenario; `make_batched_rollout` wraps it as
`jit(vmap(...))` over a leading batch axis.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from waymax_lite import agents as _agents
from waymax_lite import datatypes, metrics, simulator

AGENT_MODES = ("idm", "log")
COMPAT_MODES = ("latentdriver", "waymax")


def compat_preset(compat: str) -> dict[str, Any]:
    """The settings that differ between the two protocols (spec sections 3-5).

    'latentdriver' (the default; our AR/OR/CR/PR tables): IDM agents that reach
    the end of their log while moving are removed (`invalidate_on_end=True`), an
    invalid action removes its object (LatentDriver's patch of the update path),
    every object valid at t = 10 is an IDM agent, the final state t = 90 is not
    scored. 'waymax' (upstream Waymax): IDM agents at the end of their log keep
    their velocity, `TrajectoryUpdate.valid` is ignored by the update path,
    objects whose box overlaps another at log t = 0 replay the log instead of
    IDM, the final state is scored too.
    """
    if compat not in COMPAT_MODES:
        raise ValueError(
            f"RolloutConfig.compat must be one of {COMPAT_MODES}, got {compat!r}"
        )
    waymax = compat == "waymax"
    return {
        "sim": simulator.SimConfig(invalid_action_removes_object=not waymax),
        "idm": _agents.IDMConfig(invalidate_on_end=not waymax),
        "score_final_state": waymax,
        "exclude_overlapping_at_start": waymax,
    }


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Settings of one closed-loop episode.

    `compat` picks the protocol; the fields that depend on it default to None
    and are filled from `compat_preset(compat)` on construction, so the config
    always shows what runs. A value given explicitly wins over the preset.

    Attributes:
      num_steps: simulated steps (80 = t 10 -> 90 on WOMD).
      agents: 'idm' (reactive: IDM route policy for every valid non-SDC object) or
        'log' (non-reactive: log playback, objects appear/disappear as logged).
      compat: 'latentdriver' (default, LatentDriver's protocol) or 'waymax'
        (upstream Waymax's behaviour); see `compat_preset`.
      sim: validity rules of the update path (preset).
      idm: IDM parameters (preset: `invalidate_on_end`).
      compute_metrics: compute the per-step SDC metrics.
      score_final_state: also score the state after the last step (preset).
      exclude_overlapping_at_start: in 'idm' mode, objects whose log box overlaps
        another at t = 0 replay the log (`agents.overlapping_at_start`) (preset).
      road_edge_points: road-edge points kept near the SDC's log for offroad.
      record_actor_state: stack the SDC actor's state of every step into the output.
    """

    num_steps: int = datatypes.NUM_FUTURE_STEPS
    agents: str = "idm"
    compat: str = "latentdriver"
    sim: simulator.SimConfig | None = None
    idm: _agents.IDMConfig | None = None
    compute_metrics: bool = True
    score_final_state: bool | None = None
    exclude_overlapping_at_start: bool | None = None
    road_edge_points: int = 1024
    record_actor_state: bool = False

    def __post_init__(self):
        if self.agents not in AGENT_MODES:
            raise ValueError(
                f"RolloutConfig.agents must be one of {AGENT_MODES}, "
                f"got {self.agents!r}"
            )
        for name, value in compat_preset(self.compat).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.num_steps < 1:
            raise ValueError(
                f"RolloutConfig.num_steps must be >= 1, got {self.num_steps}"
            )
        if self.road_edge_points < 1:
            raise ValueError("RolloutConfig.road_edge_points must be >= 1")

    def protocol(self) -> dict[str, Any]:
        """What a results file records about the protocol that produced it."""
        return {
            "compat": self.compat,
            "agents": self.agents,
            "num_steps": self.num_steps,
            "score_final_state": self.score_final_state,
            "exclude_overlapping_at_start": self.exclude_overlapping_at_start,
            "idm_invalidate_on_end": self.idm.invalidate_on_end,
            "invalid_action_removes_object": self.sim.invalid_action_removes_object,
            "allow_object_injection": self.sim.allow_object_injection,
        }


@struct.dataclass
class StepMetrics:
    """SDC metrics of each scored state, each `(..., S)` with S scored steps."""

    timestep: jax.Array  # [..., S] int32
    overlap: jax.Array  # [..., S] bool
    offroad: jax.Array  # [..., S] bool
    progress: jax.Array  # [..., S] float, LatentDriver progression in [0, 1]
    route_progress: jax.Array  # [..., S] float, sdc_paths progression (0 w/o paths)
    valid: jax.Array  # [..., S] bool, SDC valid at that step


@struct.dataclass
class RolloutOutput:
    """Result of a rollout.

    Attributes:
      final_state: the state after the last step; its `sim_trajectory` holds the
        whole simulated episode (steps 0..timestep).
      metrics: per-step SDC metrics.
      actor_states: the SDC actor's state per step (leading step axis) when
        `record_actor_state`, else None.
    """

    final_state: datatypes.SimulatorState
    metrics: StepMetrics
    actor_states: Any = None


def sim_agents_actor(
    config: RolloutConfig, excluded: jax.Array | None = None
) -> _agents.Actor:
    """The actor for every object other than the SDC in the given agent mode.

    Args:
      config: rollout settings.
      excluded: `(..., A)` objects left out of IDM control (they replay the log
        through the update path), e.g. `agents.overlapping_at_start(state)`.
    """
    if config.agents == "idm":
        mask_fn = _agents.valid_non_sdc_mask
        if excluded is not None:
            mask_fn = lambda s: _agents.valid_non_sdc_mask(s) & ~excluded  # noqa: E731
        return _agents.idm_route_actor(config.idm, mask_fn)
    return _agents.log_playback_actor(_agents.non_sdc_mask)


def _score(state, road_edges, route_table) -> StepMetrics:
    result = metrics.sdc_metrics(state, road_edges, route_table)
    return StepMetrics(
        timestep=state.timestep,
        overlap=result["overlap"].value > 0,
        offroad=result["offroad"].value > 0,
        progress=result["progression"].value,
        route_progress=result["route_progression"].value,
        valid=result["progression"].valid,
    )


def rollout(
    scenario: datatypes.SimulatorState,
    sdc_actor: _agents.Actor,
    config: RolloutConfig = RolloutConfig(),
    params: Any = None,
    rng: jax.Array | None = None,
) -> RolloutOutput:
    """Runs one closed-loop episode of an unbatched scenario.

    Args:
      scenario: an unbatched state; it is `reset` to t = 10 first.
      sdc_actor: the actor that drives the SDC (its mask selects the SDC).
      config: rollout settings.
      params: passed to the SDC actor's `select_action`.
      rng: typed PRNG key, split per step; defaults to `jax.random.key(0)`.

    Returns:
      A `RolloutOutput` whose metrics have `num_steps` (+1) scored steps.
    """
    if rng is None:
        rng = jax.random.key(0)
    state = simulator.reset(scenario)
    excluded = None
    if config.agents == "idm" and config.exclude_overlapping_at_start:
        excluded = _agents.overlapping_at_start(state)
    others = sim_agents_actor(config, excluded)
    # Scenario constants of the metrics, computed once instead of every step.
    road_edges = metrics.prefilter_road_edges(state, config.road_edge_points)
    route_table = metrics.prepare_route_table(state)
    init_rng, rng = jax.random.split(rng)
    carry0 = (state, sdc_actor.init(init_rng, state), others.init(init_rng, state), rng)

    def step(carry, _):
        state, sdc_state, other_state, rng = carry
        rng, sdc_rng, other_rng = jax.random.split(rng, 3)
        scored = (
            _score(state, road_edges, route_table) if config.compute_metrics else None
        )
        sdc_out = sdc_actor.select_action(params, state, sdc_state, sdc_rng)
        other_out = others.select_action(None, state, other_state, other_rng)
        # The SDC actor is merged last so it always wins on the SDC row.
        update, controlled = _agents.merge_actor_outputs([other_out, sdc_out])
        next_state = simulator.step(state, update, controlled, config.sim)
        recorded = sdc_out.actor_state if config.record_actor_state else None
        new_carry = (next_state, sdc_out.actor_state, other_out.actor_state, rng)
        return new_carry, (scored, recorded)

    (final, _, _, _), (scored, recorded) = jax.lax.scan(
        step, carry0, xs=None, length=config.num_steps
    )
    if config.compute_metrics and config.score_final_state:
        last = _score(final, road_edges, route_table)
        scored = jax.tree.map(
            lambda seq, x: jnp.concatenate([seq, x[None]], 0), scored, last
        )
    if scored is None:
        n = config.num_steps
        scored = StepMetrics(
            timestep=jnp.zeros((n,), jnp.int32),
            overlap=jnp.zeros((n,), bool),
            offroad=jnp.zeros((n,), bool),
            progress=jnp.zeros((n,), jnp.float32),
            route_progress=jnp.zeros((n,), jnp.float32),
            valid=jnp.zeros((n,), bool),
        )
    return RolloutOutput(final_state=final, metrics=scored, actor_states=recorded)


def make_batched_rollout(
    sdc_actor: _agents.Actor,
    config: RolloutConfig = RolloutConfig(),
    params_in_axes: Any = None,
) -> Callable[[Any, datatypes.SimulatorState, jax.Array], RolloutOutput]:
    """Returns `jit(vmap(rollout))`: `fn(params, states (B, ...), rngs (B,))`.

    Args:
      sdc_actor: the SDC actor.
      config: rollout settings.
      params_in_axes: vmap axes of `params` (a pytree prefix): None = shared by
        the batch; e.g. `(None, 0)` for `(model_params, per_scenario_params)`.
    """

    def one(params, scenario, rng):
        return rollout(scenario, sdc_actor, config, params, rng)

    return jax.jit(jax.vmap(one, in_axes=(params_in_axes, 0, 0)))
