"""Batched closed-loop evaluation of SDC policies over many scenarios.

`evaluate_policy` streams scenarios in fixed-size batches through one jitted
`vmap(rollout)` (a partial last batch is padded by repeating its last scenario, so
every call has the same shapes and nothing retraces), then scores each episode with
the LatentDriver protocol (`evaluation.episode_results`) and aggregates
(`evaluation.aggregate`).

At scale: scenario `i` goes to process `i % process_count` (each rolls out on its
own devices), finished scenarios are written to a JSON-lines `episodes.EpisodeLog`
as the run goes (a rerun skips them), and the summary is aggregated from every
process's per-episode rows, so it equals a single uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from waymax_lite import (
    agents,
    datatypes,
    dynamics,
    evaluation,
    nuplan,
    rollout,
)
from waymax_lite import episodes as _episodes

BUILTIN_POLICIES = ("log", "expert", "constant_velocity", "stationary")


def builtin_sdc_actor(name: str) -> agents.Actor:
    """A built-in SDC policy by name.

    'log': log playback of the SDC (the "Logged Oracle"); 'expert': inverse of the
    log through the bicycle model, then forward (kinematically limited replay);
    'constant_velocity': keeps its current velocity, stepped through the bicycle
    model (its yaw turns to the velocity heading); 'stationary': stays put.
    """
    if name == "log":
        return agents.log_playback_actor(agents.sdc_mask)
    if name == "expert":
        return agents.expert_actor(dynamics.InvertibleBicycleModel(), agents.sdc_mask)
    if name == "constant_velocity":
        return agents.constant_velocity_actor(
            agents.sdc_mask, dynamics=dynamics.InvertibleBicycleModel()
        )
    if name == "stationary":
        return agents.stationary_actor(agents.sdc_mask)
    raise ValueError(f"unknown SDC policy {name!r}; choose from {BUILTIN_POLICIES}")


@dataclasses.dataclass
class EvalResult:
    """Per-episode results and their aggregate.

    Attributes:
      episodes: name -> `(N,)` array (OR, CR, PR, AR@tau ..., intention, index).
      summary: `evaluation.aggregate` output (x100 values, per class).
      scenario_ids: the N scenario ids in evaluation order.
      seconds: wall time of the rollouts (compile included).
      scenario_steps: N x simulated steps.
      protocol: `RolloutConfig.protocol()` of the run (compat mode and the
        settings it selects); results files record it.
    """

    episodes: dict[str, np.ndarray]
    summary: dict[str, Any]
    scenario_ids: list[str]
    seconds: float
    scenario_steps: int
    protocol: dict[str, Any] = dataclasses.field(default_factory=dict)


def batch_sharding(batch_size: int) -> jax.sharding.NamedSharding | None:
    """Shards the scenario axis over all devices, or None on one device.

    With several devices (GPUs, or CPU devices from
    `--xla_force_host_platform_device_count`) the batch is placed with a
    `NamedSharding` over a 1-D mesh and `jit(vmap(rollout))` runs data-parallel;
    scenarios are independent, so results equal the single-device ones.
    """
    devices = jax.local_devices()  # several processes: each shards its own batch
    n = len(devices)
    if n == 1:
        return None
    if batch_size % n:
        raise ValueError(f"batch_size {batch_size} is not a multiple of {n} devices")
    # Auto axes: XLA propagates the sharding through the vmapped rollout.
    mesh = jax.sharding.Mesh(
        np.asarray(devices), ("scenarios",), axis_types=(jax.sharding.AxisType.Auto,)
    )
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("scenarios"))


def _intention(state: datatypes.SimulatorState) -> int:
    log = jax.tree.map(np.asarray, state.log_trajectory)
    sdc = int(np.argmax(np.asarray(state.object_metadata.is_sdc)))
    xy = np.stack([log.x[sdc], log.y[sdc]], -1)
    return int(evaluation.intention_class(xy, log.yaw[sdc], log.valid[sdc]))


@functools.lru_cache(maxsize=8)
def _nuplan_scorer(num_steps: int):
    """jit(vmap) of `nuplan.episode_scores` over a batch of final states."""
    return jax.jit(
        jax.vmap(lambda s: nuplan.episode_scores(s, datatypes.CURRENT_INDEX, num_steps))
    )


def _indexed_batches(
    items: Iterable[tuple[int, datatypes.SimulatorState]],
    batch_size: int,
    multiple: int = 1,
) -> Iterator[tuple[datatypes.SimulatorState, list[int]]]:
    """`(batch, indices of its real scenarios)`; the last batch is padded.

    Every batch has `batch_size` scenarios (one compiled program per run),
    except when there are fewer scenarios than that in all: the one batch is
    then padded only to a multiple of `multiple` (the local devices), so that
    evaluating one scene does not roll out `batch_size` copies of it.
    """
    iterator = iter(items)
    first = True
    while True:
        chunk = list(itertools.islice(iterator, batch_size))
        if not chunk:
            return
        size = batch_size
        if first and len(chunk) < batch_size:
            size = min(batch_size, -(-len(chunk) // multiple) * multiple)
        first = False
        indices = [i for i, _ in chunk]
        states = [s for _, s in chunk]
        states += [states[-1]] * (size - len(states))
        host = [jax.tree.map(np.asarray, s) for s in states]
        yield jax.tree.map(lambda *xs: np.stack(xs), *host), indices


def evaluate_policy(
    scenarios: Iterable[Any],
    sdc_actor: agents.Actor,
    config: rollout.RolloutConfig = rollout.RolloutConfig(),
    params: Any = None,
    batch_size: int = 32,
    seed: int = 0,
    progress: bool = True,
    total: int | None = None,
    description: str = "eval",
    scenario_params_fn: Any = None,
    nuplan_score: bool = True,
    episodes_path: str | os.PathLike | None = None,
    identity: Mapping[str, Any] | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
) -> EvalResult:
    """Rolls out `sdc_actor` on every scenario and scores the episodes.

    Args:
      scenarios: unbatched states of equal capacities, or `(index, state)`
        pairs, or a source `keep -> iterable of (index, state)` that skips the
        indices `keep` rejects before decoding them (other processes' and
        finished scenarios), e.g. `partial(cli.iter_scenarios, data, num,
        indexed=True)` called with `keep=`.
      sdc_actor: the SDC policy.
      config: rollout settings (agent mode, steps).
      params: the actor's params (shared by all scenarios).
      batch_size: scenarios per jitted call.
      seed: base seed; scenario i gets `fold_in(key(seed), i)`.
      progress: show a tqdm progress bar.
      total: number of scenarios, for the progress bar.
      description: progress-bar label.
      scenario_params_fn: optional host function `state -> pytree` computed once
        per scenario (e.g. reference lines); the actor then receives
        `(params, per_scenario)` with the per-scenario part batched.
      nuplan_score: also score every episode with nuPlan's CLS
        (`nuplan.episode_scores`): per-episode terms in `episodes`, their means
        (x100) in `summary` (`CLS`, and `cls_terms`).
      episodes_path: a JSON-lines `episodes.EpisodeLog` of this process's
        finished scenarios, written as the run goes; scenarios already in it
        are not rolled out again (resume).
      identity: what makes the run (checkpoint, data, ...), stored in the log's
        header together with `description`, the protocol, `seed` and the
        process layout; a log of another run is refused.
      process_index, process_count: this process's share, scenario `i` to
        process `i % process_count` (default: jax's); the summary covers the
        scenarios of every process (gathered with a collective).

    Returns:
      An `EvalResult` over all scenarios (of every process), sorted by index;
      `seconds` and `scenario_steps` count this process's rollouts of this call.
    """
    import time

    from tqdm.auto import tqdm

    pi = jax.process_index() if process_index is None else process_index
    pc = jax.process_count() if process_count is None else process_count
    log = None
    if episodes_path is not None:
        ident = {
            "description": description,
            "protocol": config.protocol(),
            "seed": seed,
            "nuplan_score": nuplan_score,
            "processes": [pi, pc],
            **dict(identity or {}),
        }
        log = _episodes.EpisodeLog(episodes_path, evaluation.to_json(ident))
    done = log.done if log is not None else frozenset()

    def mine(i: int) -> bool:
        return i % pc == pi and i not in done

    def own() -> Iterator[tuple[int, datatypes.SimulatorState]]:
        items = scenarios(keep=mine) if callable(scenarios) else scenarios
        for k, item in enumerate(items):
            i, state = item if isinstance(item, tuple) else (k, item)
            if mine(i):
                yield int(i), state

    in_axes = None if scenario_params_fn is None else (None, 0)
    fn = rollout.make_batched_rollout(sdc_actor, config, params_in_axes=in_axes)
    score_fn = _nuplan_scorer(config.num_steps) if nuplan_score else None
    full_sharding = batch_sharding(batch_size)  # fails now if devices cannot split it
    base = jax.random.key(seed)
    rows: list[dict[str, Any]] = []
    left = None if total is None else max(total - len(done), 0)
    bar = tqdm(total=left, desc=description, unit="scn", disable=not progress)
    start = time.perf_counter()
    computed = 0
    devices = len(jax.local_devices())

    def prepare(batch, indices):
        """The host inputs of one batch's rollout."""
        size = len(batch.timestep)
        # Only a lone batch shorter than `batch_size` needs its own placement.
        sharding = full_sharding if size == batch_size else batch_sharding(size)
        num_real = len(indices)
        padded = np.asarray(indices + [indices[-1]] * (size - num_real))
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(padded))
        call_params = params
        if scenario_params_fn is not None:
            per = [
                scenario_params_fn(jax.tree.map(lambda x, i=i: x[i], batch))
                for i in range(size)
            ]
            stacked = jax.tree.map(
                lambda *xs: np.stack([np.asarray(x) for x in xs]), *per
            )
            call_params = (params, stacked)
        if sharding is not None:
            batch, keys = jax.device_put((batch, keys), sharding)
            if scenario_params_fn is not None:
                call_params = (params, jax.device_put(call_params[1], sharding))
        return batch, indices, (call_params, batch, keys)

    def collect(batch, indices, out) -> int:
        """Waits for one batch's rollout and scores its episodes."""
        num_real = len(indices)
        m = jax.tree.map(lambda x, n=num_real: np.asarray(x)[:n], out.metrics)
        ep = evaluation.episode_results(m.overlap, m.offroad, m.progress, m.valid)
        ep = {k: np.asarray(v) for k, v in ep.items()}
        ones = [jax.tree.map(lambda x, i=i: x[i], batch) for i in range(num_real)]
        ep["intention"] = np.asarray([_intention(o) for o in ones], np.int32)
        ep["route_progress"] = np.asarray(m.route_progress)[:, -1]
        if score_fn is not None:
            sc = jax.device_get(score_fn(out.final_state))
            ep.update({k: np.asarray(v)[:num_real] for k, v in sc.items()})
        ids = [datatypes.decode_scenario_id(o.scenario_id) for o in ones]
        new = _episodes.rows_from_batch(ep, indices, ids)
        if log is not None:
            log.append(new)
        rows.extend(new)
        bar.update(num_real)
        return num_real

    # One rollout in flight: the next batch's scenarios are generated or
    # decoded, and their inputs built, while the previous batch runs (its
    # scoring waits until then, so that it does not queue behind the next).
    batches = _indexed_batches(own(), batch_size, devices)
    in_flight = None
    while True:
        try:
            item = next(batches, None)
            prepared = None if item is None else prepare(*item)
        except BaseException:
            if in_flight is not None:  # a read error or an interrupt loses nothing
                collect(*in_flight)
            raise
        if in_flight is not None:
            computed += collect(*in_flight)
            in_flight = None
        if prepared is None:
            break
        batch, indices, args = prepared
        in_flight = (batch, indices, fn(*args))
    bar.close()
    seconds = time.perf_counter() - start
    if log is not None:
        rows = list(log.rows.values())
    if pc > 1:
        rows = _episodes.gather_rows(rows)
    if not rows:
        raise ValueError("evaluate_policy got no scenarios")
    episodes, ids, _ = _episodes.episodes_from_rows(rows)
    summary = evaluation.aggregate(episodes, episodes["intention"])
    if score_fn is not None:
        cls = nuplan.aggregate(episodes)
        summary[nuplan.CLS_KEY] = cls.pop(nuplan.CLS_KEY)
        summary["cls_terms"] = cls
    return EvalResult(
        episodes=episodes,
        summary=summary,
        scenario_ids=ids,
        seconds=seconds,
        scenario_steps=computed * config.num_steps,
        protocol=config.protocol(),
    )
