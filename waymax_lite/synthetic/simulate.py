"""Simulating the traffic of whole episodes (host numpy, 10 Hz).

An episode is scenario `index` of a split, drawn at some attempt: its road
network, its agents and `cfg.warmup_steps + 91 + extra_steps` simulated
steps, the last `91 + extra_steps` of them recorded. `simulate_many` steps
several episodes together; each is exactly what it would be alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from waymax_lite import datatypes
from waymax_lite.synthetic import splits, traffic
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.layouts import build_network
from waymax_lite.synthetic.network import RoadNetwork
from waymax_lite.synthetic.population import populate, source_lanes, spawn_sources

__all__ = [
    "NUM_T",
    "EpisodeKey",
    "SimulatedEpisode",
    "choose_layout",
    "scenario_layout",
    "simulate",
    "simulate_many",
]

NUM_T = datatypes.NUM_TIMESTEPS


@dataclasses.dataclass(frozen=True)
class EpisodeKey:
    """Which episode: scenario `index` of `split`, drawn at `attempt` (0, 1...)."""

    split: str
    index: int
    attempt: int


@dataclasses.dataclass(frozen=True)
class SimulatedEpisode:
    """A simulated episode.

    Attributes:
      key: which episode.
      rng: the episode's generator, after all draws of the simulation.
      net: its road network.
      sim: its simulation; `sim.history` holds the recorded steps.
      sdc: the SDC's agent index.
      layout: the layout's name.
      movement: the SDC's planned manoeuvre.
      lane_change: whether the SDC intends a lane change.
      sdc_lanes: `[T]` the SDC's lane id at each recorded step (-1 when
        inactive).
    """

    key: EpisodeKey
    rng: np.random.Generator
    net: RoadNetwork
    sim: traffic.Sim
    sdc: int
    layout: str
    movement: str
    lane_change: bool
    sdc_lanes: list


def choose_layout(rng, cfg: SyntheticConfig) -> str:
    """Draws a layout name from `cfg.layouts` (one draw from `rng`)."""
    names = [n for n, _ in cfg.layouts]
    w = np.array([float(wt) for _, wt in cfg.layouts])
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def scenario_layout(split: str, index: int, cfg: SyntheticConfig | None = None) -> str:
    """The layout of scenario `index` of `split` without generating it (the
    `ScenarioInfo.layout` that `generate_scenario` reports)."""
    cfg = SyntheticConfig() if cfg is None else cfg
    return choose_layout(splits.scenario_rng(split, index, 0), cfg)


def simulate(key: EpisodeKey, cfg: SyntheticConfig, extra_steps=0):
    """The `SimulatedEpisode` of `key` (`simulate_many` of one episode)."""
    return simulate_many(key.split, [(key.index, key.attempt)], cfg, extra_steps)[0]


def simulate_many(split: str, jobs, cfg: SyntheticConfig, extra_steps=0) -> list:
    """The traffic of episodes `jobs = [(index, attempt), ...]`, stepped together.

    Each episode is exactly what it would be alone (its own generator,
    network and agents); batching only shares the array work of a step.

    Returns:
      One `SimulatedEpisode` per job, in order.
    """
    table = traffic.RouteTable(64 * len(jobs))
    eps, rates = [], []
    for index, attempt in jobs:
        # The layout is drawn from the attempt-0 stream so re-draws keep the
        # layout mix.
        layout = choose_layout(splits.scenario_rng(split, index, 0), cfg)
        rng = splits.scenario_rng(split, index, attempt)
        if attempt == 0:
            choose_layout(rng, cfg)
        net = build_network(layout, rng)
        t0 = -cfg.warmup_steps * traffic.DT
        sim = traffic.Sim(net, rng, t0, table)
        sdc, movement, lc = populate(net, rng, sim, cfg)
        rates.append(float(rng.uniform(0.05, 0.3)))
        key = EpisodeKey(split, index, attempt)
        eps.append(SimulatedEpisode(key, rng, net, sim, sdc, layout, movement, lc, []))
    sims = [ep.sim for ep in eps]
    sources = [source_lanes(ep.net) for ep in eps]
    total = cfg.warmup_steps + NUM_T + extra_steps
    for k in range(total):
        for ep, rate, src in zip(eps, rates, sources, strict=True):
            if k >= cfg.warmup_steps:
                ep.sim.record()
                ep.sdc_lanes.append(
                    ep.sim.lane_of(ep.sdc) if ep.sim.active[ep.sdc] else -1
                )
            if k < total - 1:
                spawn_sources(ep.net, ep.rng, ep.sim, rate, src)
        if k < total - 1:
            traffic.step_all(sims)
    return eps
