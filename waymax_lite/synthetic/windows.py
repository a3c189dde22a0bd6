"""Cutting the 91-step windows of a simulated episode and checking them.

`episode_windows` builds an episode's roadgraph and checks once, then cuts
window w at recorded step `w * stride`; `window` rejects a window whose SDC
leaves the map, goes off-road or overlaps another object, removes off-road
vehicles and overlapping tracks, and assembles the rest (`assemble`).
"""

from __future__ import annotations

import collections

import numpy as np

from waymax_lite.synthetic import splits
from waymax_lite.synthetic.assemble import WindowLog, assemble
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.log_checks import EpisodeLogs, edge_arrays, episode_logs
from waymax_lite.synthetic.roadgraph import build_roadgraph
from waymax_lite.synthetic.simulate import NUM_T, SimulatedEpisode

__all__ = ["episode_windows", "window"]

_FAILS = collections.Counter()  # rejection reasons of windows (diagnostics only)


def episode_windows(
    cfg: SyntheticConfig, ep: SimulatedEpisode, num_windows: int, stride: int, last_err
):
    """The accepted windows of one simulated episode, and the last rejection.

    With one window its generator is the episode's; with several, window w
    draws from a stream of its own (independent of the others).

    Returns:
      `(windows, last_err)`: `[(flat, ScenarioInfo)]` with `info.window` set,
      and the reason of the last rejected window (`last_err` when none was).
    """
    # The roadgraph depends on the network only: built once per episode.
    rg = build_roadgraph(ep.net, cfg.max_num_rg_points)
    logs = episode_logs(ep.sim, ep.sdc, cfg.sensor_range, edge_arrays(rg))
    out = []
    for w in range(num_windows):
        if num_windows == 1:
            rng = ep.rng
        else:  # each window its own stream: independent of the others
            seed = splits.get_split(ep.key.split).seed
            rng = np.random.default_rng(
                np.random.SeedSequence(
                    [seed, int(ep.key.index), ep.key.attempt, 1000 + w]
                )
            )
        res = window(cfg, ep, rg, logs, rng, w * stride)
        if isinstance(res, str):
            last_err = res
            _FAILS[res] += 1
            continue
        res[1].window = w
        out.append(res)
    return out, last_err


def window(
    cfg: SyntheticConfig,
    ep: SimulatedEpisode,
    rg: dict,
    logs: EpisodeLogs,
    rng: np.random.Generator,
    start: int,
):
    """One accepted window `(flat, info)`, or the reason (str) it is rejected.

    Args:
      cfg: the generation options.
      ep: the simulated episode.
      rg: the episode's roadgraph (`build_roadgraph`; the window's flat gets
        its own copy).
      logs: the episode's `EpisodeLogs`.
      rng: the window's generator.
      start: the window's first recorded step.

    Off-road vehicles are removed; then, while boxes overlap, the track in the
    most overlapping pairs (never the SDC) is removed. An SDC overlap rejects
    the window unless this is the last attempt.
    """
    sim, sdc = ep.sim, ep.sdc
    steps = slice(start, start + NUM_T)
    x, y, yaw, vx, vy, valid = (
        a[:, steps].copy()
        for a in (logs.x, logs.y, logs.yaw, logs.vx, logs.vy, logs.valid)
    )
    size = logs.size
    if not valid[sdc].all():
        return "sdc left the map"
    rg = {k: v.copy() for k, v in rg.items()}
    if logs.offroad[sdc, steps].any():
        return "sdc offroad"
    n = len(sim.kind)
    # vehicles offroad (raw rate) -> removed
    m = valid & logs.vehicle[:, None]
    raw_steps = int(m.sum())
    raw_off = dropped_off = 0
    dropped = np.zeros(n, bool)
    if raw_steps:
        off_steps = logs.offroad[:, steps] & m
        raw_off = int(off_steps.sum())
        dropped = off_steps.any(1)
        valid[dropped] = False
        dropped_off = int(dropped.sum())
    t, i, j = logs.overlaps.T
    in_window = (t >= start) & (t < start + NUM_T) & ~dropped[i] & ~dropped[j]
    pairs = logs.overlaps[in_window] - np.array([start, 0, 0])
    attempt = ep.key.attempt
    if len(pairs) and (pairs[:, 1:] == sdc).any() and attempt < cfg.max_attempts - 1:
        return "sdc overlap"
    dropped_ov = 0
    while len(pairs):
        cnt = np.bincount(pairs[:, 1:].ravel(), minlength=n)
        cnt[sdc] = -1
        worst = int(np.argmax(cnt))
        valid[worst] = False
        dropped_ov += 1
        keep = (pairs[:, 1] != worst) & (pairs[:, 2] != worst)
        pairs = pairs[keep]
    log = WindowLog(
        x, y, yaw, vx, vy, valid, size, ep.sdc_lanes[start : start + NUM_T], start
    )
    flat, info = assemble(cfg, ep, log, rg, rng)
    info.attempts = attempt + 1
    info.dropped_overlap = dropped_ov
    info.dropped_offroad = dropped_off
    info.raw_vehicle_offroad_steps = raw_off
    info.raw_vehicle_steps = raw_steps
    return flat, info
