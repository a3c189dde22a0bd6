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
from waymax_lite import datatypes, geometry, metrics, simulator

AGENT_MODES = ("idm", "log")
COMPAT_MODES = ("latentdriver", "waymax")


def compat_preset(compat: str) -> dict[str, Any]:
    """The settings that differ between the two protocols (docs/simulator.md).

    'latentdriver' (the default; our AR/OR/CR/PR tables): IDM agents that reach
    the end of their log while moving are removed (`invalidate_on_end=True`), an
    invalid action removes its object (LatentDriver's patch of the update path),
    every object valid at t = 10 is an IDM agent, the final state t = 90 is not
    scored. 'waymax' (upstream Waymax): IDM agents at the end of their log keep
    their velocity (and still advance by IDM's step), IDM rounds as Waymax does
    (`IDMConfig.waymax_rounding`), `TrajectoryUpdate.valid` is ignored by the
    update path, replayed objects ('log' agents) are left out of the control
    mask so their validity is the log's, objects whose box overlaps another at
    log t = 0 replay the log instead of IDM, the final state is scored too.
    """
    if compat not in COMPAT_MODES:
        raise ValueError(
            f"RolloutConfig.compat must be one of {COMPAT_MODES}, got {compat!r}"
        )
    waymax = compat == "waymax"
    return {
        "sim": simulator.SimConfig(invalid_action_removes_object=not waymax),
        "idm": _agents.IDMConfig(invalidate_on_end=not waymax, waymax_rounding=waymax),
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
      object_metrics: also compute Waymax's per-step metric workload for every
        object (overlap, offroad, kinematic infeasibility; `StepMetrics.objects`).
      object_edge_points: static capacity of the road-edge set that the
        all-object offroad searches (the valid type-15/16 samples, compacted once
        per scenario); exact while the scene has at most this many, which
        `StepMetrics.objects["edges_fit"]` reports.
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
    object_metrics: bool = False
    object_edge_points: int = 8192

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
        if self.object_edge_points < 1:
            raise ValueError("RolloutConfig.object_edge_points must be >= 1")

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
    # With `object_metrics`: overlap, offroad, infeasible `[..., S, A]` bool,
    # edges_fit and exact `[..., S]` bool; None otherwise.
    objects: dict[str, jax.Array] | None = None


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

    In 'log' mode with `compat="waymax"` the actor controls no row (the update
    path replays the log, validity included, as Waymax does for objects outside
    its control mask); in 'latentdriver' it controls every non-SDC row with the
    log's poses and validity, which the LatentDriver patch of the update path
    turns into the same log validity.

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
    if config.compat == "waymax":
        # Waymax leaves replayed objects out of the control mask, so the update
        # path takes their poses and their validity from log[t + 1]; as
        # controlled rows, objects that leave the log would stay valid.
        return _agents.log_playback_actor(_agents.no_object_mask)
    return _agents.log_playback_actor(_agents.non_sdc_mask)


EDGE_BLOCK = 16  # consecutive edge samples per block of the edge index


def compact_road_edges(
    roadgraph: datatypes.RoadgraphPoints, k: int
) -> dict[str, jax.Array]:
    """The valid road-edge samples (types 15/16) in index order, `k` slots.

    Each kept sample carries its predecessor's direction and id (the offroad
    metric's prior-index rule), so searching this set gives exactly what the
    metric gives on the full roadgraph while the scene has at most `k` edges.

    Returns:
      dict of `xy (k, 2)`, `z (k,)`, `dir (k, 2)`, `ids (k,)`, `prior_dir`,
      `prior_ids`, `valid (k,)` and `fits ()` (count <= k).
    """
    rg = roadgraph
    k = -(-k // EDGE_BLOCK) * EDGE_BLOCK  # whole blocks for the edge index
    cand = metrics.is_road_edge(rg)
    idx = jnp.nonzero(cand, size=k, fill_value=0)[0]
    prior = jnp.maximum(idx - 1, 0)
    count = jnp.sum(cand)
    return {
        "xy": rg.xy[idx],
        "z": rg.z[idx],
        "dir": rg.dir_xy[idx],
        "ids": rg.ids[idx],
        "prior_dir": rg.dir_xy[prior],
        "prior_ids": rg.ids[prior],
        "valid": jnp.arange(k) < count,
        "fits": count <= k,
    }


def edge_cells(
    edges: dict[str, jax.Array],
    z_range: tuple[jax.Array, jax.Array],
    grid: int,
    capacity: int,
    margin: float = 20.0,
) -> dict[str, jax.Array]:
    """A `grid x grid` index over `compact_road_edges`, built once per scenario.

    Edge samples are grouped in blocks of `EDGE_BLOCK` consecutive samples. Cell
    c lists every block that can hold the nearest sample (offroad's stretched
    distance) to a query inside c with z in `z_range`: a block is kept iff the
    lower bound of its bounding box's distance to the cell is at most an upper
    bound of the nearest distance (the farthest-corner distance to every 8th
    sample), so the exact nearest sample and all its ties are always listed. A
    cell with more than `capacity` such blocks is marked `full`.

    Returns:
      dict of `lo (2,)`, `size (2,)` (cell size), `table (grid^2, capacity)`
      (block indices, -1 = empty), `full (grid^2,)`, `z_lo`, `z_hi`.
    """
    xy, z, valid = edges["xy"], edges["z"], edges["valid"]
    far = 1e9
    lo = jnp.min(jnp.where(valid[:, None], xy, far), 0) - margin
    hi = jnp.max(jnp.where(valid[:, None], xy, -far), 0) + margin
    size = jnp.maximum((hi - lo) / grid, 1e-3)
    corner = lo + jnp.arange(grid)[:, None] * size  # (grid, 2)
    x0 = jnp.repeat(corner[:, 0], grid)[:, None]  # (C, 1)
    y0 = jnp.tile(corner[:, 1], grid)[:, None]
    x1, y1 = x0 + size[0], y0 + size[1]
    z_lo, z_hi = z_range
    nb = xy.shape[0] // EDGE_BLOCK
    bv = valid.reshape(nb, EDGE_BLOCK)
    bxy = xy.reshape(nb, EDGE_BLOCK, 2)
    bz = z.reshape(nb, EDGE_BLOCK)
    bmin = jnp.min(jnp.where(bv[..., None], bxy, far), 1)  # (nb, 2)
    bmax = jnp.max(jnp.where(bv[..., None], bxy, -far), 1)
    bzmin = jnp.min(jnp.where(bv, bz, far), 1)
    bzmax = jnp.max(jnp.where(bv, bz, -far), 1)
    gx = jnp.maximum(jnp.maximum(x0 - bmax[None, :, 0], bmin[None, :, 0] - x1), 0.0)
    gy = jnp.maximum(jnp.maximum(y0 - bmax[None, :, 1], bmin[None, :, 1] - y1), 0.0)
    gz = metrics.Z_STRETCH * jnp.maximum(jnp.maximum(z_lo - bzmax, bzmin - z_hi), 0.0)
    lower = jnp.where(
        jnp.any(bv, -1)[None], gx * gx + gy * gy + gz[None] ** 2, jnp.inf
    )  # (C, nb)
    px, py, sv = xy[None, ::8, 0], xy[None, ::8, 1], valid[None, ::8]
    fx = jnp.maximum(jnp.abs(px - x0), jnp.abs(px - x1))
    fy = jnp.maximum(jnp.abs(py - y0), jnp.abs(py - y1))
    fz = metrics.Z_STRETCH * jnp.maximum(
        jnp.abs(z[None, ::8] - z_lo), jnp.abs(z[None, ::8] - z_hi)
    )
    upper = jnp.min(jnp.where(sv, fx * fx + fy * fy + fz * fz, jnp.inf), -1)
    keep = lower <= upper[:, None]  # (C, nb)
    pos = jnp.cumsum(keep, -1) - 1
    rows = jnp.broadcast_to(jnp.arange(grid * grid)[:, None], keep.shape)
    cols = jnp.where(keep & (pos < capacity), pos, capacity)
    ids = jnp.broadcast_to(jnp.arange(nb, dtype=jnp.int32), keep.shape)
    table = jnp.full((grid * grid, capacity + 1), -1, jnp.int32)
    table = table.at[rows, cols].set(ids, mode="drop")[:, :capacity]
    return {
        "lo": lo,
        "size": size,
        "table": table,
        "full": jnp.sum(keep, -1) > capacity,
        "z_lo": z_lo,
        "z_hi": z_hi,
    }


def _nearest_edge(q, qz, qvalid, edges, indexes, grid, fallback):
    """Index of the nearest edge sample of each query, as `metrics` finds it.

    Each query uses the first index whose z range holds its z; a query outside
    every index's grid or z range, or in a full cell, gets a brute-force search
    (at most `fallback` of them per call).

    Returns:
      `(idx (Q,), exact ())`, exact = every valid query was answered exactly.
    """
    nq = q.shape[0]
    big = jnp.iinfo(jnp.int32).max
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *indexes)
    in_z = (qz[None] >= stacked["z_lo"][:, None]) & (
        qz[None] <= stacked["z_hi"][:, None]
    )
    which = jnp.argmax(in_z, 0)  # (Q,)
    lo, size = stacked["lo"][which], stacked["size"][which]
    c = jnp.floor((q - lo) / size).astype(jnp.int32)
    ok = jnp.all((c >= 0) & (c < grid), -1) & jnp.any(in_z, 0)
    c = jnp.clip(c, 0, grid - 1)
    cell = c[:, 0] * grid + c[:, 1]
    ok = ok & ~stacked["full"][which, cell]
    blocks = stacked["table"][which, cell]  # (Q, capacity)
    ci = (
        jnp.maximum(blocks, 0)[..., None] * EDGE_BLOCK + jnp.arange(EDGE_BLOCK)
    ).reshape(nq, -1)
    cand_ok = jnp.repeat(blocks >= 0, EDGE_BLOCK, axis=-1) & edges["valid"][ci]
    dx = q[:, None, 0] - edges["xy"][ci, 0]
    dy = q[:, None, 1] - edges["xy"][ci, 1]
    dz = metrics.Z_STRETCH * (qz[:, None] - edges["z"][ci])
    d2 = jnp.where(cand_ok, dx * dx + dy * dy + dz * dz, jnp.inf)
    best = jnp.min(d2, -1, keepdims=True)
    # Ties go to the lowest index, as argmin over the full roadgraph does.
    idx = jnp.where(ok, jnp.min(jnp.where(d2 == best, ci, big), -1), big)
    todo = qvalid & ~ok
    pick = jnp.nonzero(todo, size=fallback, fill_value=0)[0]
    fq, fz = q[pick], qz[pick]
    dx = fq[:, 0:1] - edges["xy"][None, :, 0]
    dy = fq[:, 1:2] - edges["xy"][None, :, 1]
    dz = metrics.Z_STRETCH * (fz[:, None] - edges["z"][None, :])
    d2 = jnp.where(edges["valid"][None], dx * dx + dy * dy + dz * dz, jnp.inf)
    brute = geometry.first_argmin(d2)
    n_todo = jnp.sum(todo)
    slot = jnp.where(jnp.arange(fallback) < n_todo, pick, nq)
    idx = idx.at[slot].set(brute, mode="drop")
    return jnp.where(idx == big, 0, idx), n_todo <= fallback


def _objects_offroad(cur, edges, indexes, grid, fallback):
    """`metrics.offroad` of every valid object `(A,)` (invalid slots: False)."""
    corners = cur.bbox_corners  # (A, 4, 2)
    a = corners.shape[0]
    xy = corners.reshape(a * 4, 2)
    z = jnp.repeat(cur.z, 4)
    i, exact = _nearest_edge(
        xy, z, jnp.repeat(cur.valid, 4), edges, indexes, grid, fallback
    )
    rel = xy - edges["xy"][i]
    c = geometry.cross2(rel, edges["dir"][i])
    c_prior = geometry.cross2(rel, edges["prior_dir"][i])
    use_prior = (edges["ids"][i] == edges["prior_ids"][i]) & (c_prior < c)
    c = jnp.where(use_prior, c_prior, c)
    dist = jnp.linalg.norm(rel, axis=-1) * jnp.sign(c)
    has_edges = jnp.any(edges["valid"])
    off = jnp.any(dist.reshape(a, 4) > 0, axis=-1) & has_edges & cur.valid
    return off, exact


def object_edge_indexes(state, edges, grid: int, capacity: int):
    """The `edge_cells` indexes for a reset state: one for the z range of the
    objects valid at the current step, one for the others' (frozen) z."""
    cur = jax.tree.map(lambda a: a[..., 0], state.sim_trajectory.at(state.timestep))
    out = []
    for group in (cur.valid, ~cur.valid):
        z_lo = jnp.min(jnp.where(group, cur.z, jnp.inf))
        z_hi = jnp.max(jnp.where(group, cur.z, -jnp.inf))
        out.append(edge_cells(edges, (z_lo, z_hi), grid, capacity))
    return tuple(out)


EDGE_GRID, EDGE_CELL_CAPACITY, EDGE_FALLBACK = 48, 24, 32


def object_metrics(state, edges, indexes, max_accel: float) -> dict[str, jax.Array]:
    """Waymax's per-step metric workload for all objects of an unbatched state.

    Overlap and kinematic infeasibility are `metrics.overlap` and
    `metrics.kinematic_infeasibility`. Offroad equals `metrics.offroad` for every
    valid object (invalid slots, whose placeholder boxes Waymax also scores, are
    False), found through `object_edge_indexes`; `exact` is False on a step where
    more queries than the brute-force budget fell outside the indexes.
    """
    cur = jax.tree.map(lambda a: a[..., 0], state.sim_trajectory.at(state.timestep))
    offroad, exact = _objects_offroad(cur, edges, indexes, EDGE_GRID, EDGE_FALLBACK)
    return {
        "overlap": metrics.overlap(state).value > 0,
        "offroad": offroad,
        "infeasible": metrics.kinematic_infeasibility(state, max_accel).masked_value()
        > 0,
        "edges_fit": edges["fits"],
        "exact": exact & edges["fits"],
    }


def _score(
    state, road_edges, route_table, config=None, edges=None, indexes=None
) -> StepMetrics:
    result = metrics.sdc_metrics(state, road_edges, route_table)
    objects = None
    if config is not None and config.object_metrics:
        accel = (
            metrics.UPSTREAM_MAX_ACCEL
            if config.compat == "waymax"
            else metrics.LD_MAX_ACCEL
        )
        objects = object_metrics(state, edges, indexes, accel)
    return StepMetrics(
        timestep=state.timestep,
        overlap=result["overlap"].value > 0,
        offroad=result["offroad"].value > 0,
        progress=result["progression"].value,
        route_progress=result["route_progression"].value,
        valid=result["progression"].valid,
        objects=objects,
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
    edges = indexes = None
    if config.object_metrics:
        edges = compact_road_edges(state.roadgraph_points, config.object_edge_points)
        indexes = object_edge_indexes(state, edges, EDGE_GRID, EDGE_CELL_CAPACITY)
    init_rng, rng = jax.random.split(rng)
    carry0 = (state, sdc_actor.init(init_rng, state), others.init(init_rng, state), rng)

    def step(carry, _):
        state, sdc_state, other_state, rng = carry
        rng, sdc_rng, other_rng = jax.random.split(rng, 3)
        scored = (
            _score(state, road_edges, route_table, config, edges, indexes)
            if config.compute_metrics
            else None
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
        last = _score(final, road_edges, route_table, config, edges, indexes)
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
    compiler_options: dict[str, Any] | None = None,
) -> Callable[[Any, datatypes.SimulatorState, jax.Array], RolloutOutput]:
    """Returns `jit(vmap(rollout))`: `fn(params, states (B, ...), rngs (B,))`.

    Args:
      sdc_actor: the SDC actor.
      config: rollout settings.
      params_in_axes: vmap axes of `params` (a pytree prefix): None = shared by
        the batch; e.g. `(None, 0)` for `(model_params, per_scenario_params)`.
      compiler_options: XLA options of the compiled program (`jax.jit`'s).
    """

    def one(params, scenario, rng):
        return rollout(scenario, sdc_actor, config, params, rng)

    return jax.jit(
        jax.vmap(one, in_axes=(params_in_axes, 0, 0)),
        compiler_options=compiler_options,
    )
