"""Turning one window of a simulated episode into WOMD-layout arrays.

`assemble` lays out a window's tracks, traffic lights, roadgraph and SDC
paths as a "flat" dict of numpy arrays (the fields of a `SimulatorState`,
91 steps, current index 10) plus its `ScenarioInfo`; `state_from_flat` turns
flat dicts (stacked with `stack_flat`) into a `SimulatorState`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from waymax_lite import datatypes, evaluation
from waymax_lite.synthetic import expert, splits, traffic
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.network import RoadNetwork
from waymax_lite.synthetic.polylines import wrap
from waymax_lite.synthetic.simulate import NUM_T, SimulatedEpisode

__all__ = ["ScenarioInfo", "WindowLog", "assemble", "stack_flat", "state_from_flat"]


@dataclasses.dataclass
class ScenarioInfo:
    """Host-side facts about one generated scenario."""

    split: str
    index: int
    scenario_id: str
    layout: str
    movement: str  # planned SDC manoeuvre (straight/left/right/uturn/ringN)
    intention: int  # waymax_lite.evaluation intention class of the SDC log
    intention_name: str
    attempts: int
    num_objects: int  # valid tracks kept
    dropped_overlap: int  # non-SDC tracks removed because their boxes overlapped
    dropped_offroad: int  # vehicles removed because a corner left the road
    raw_vehicle_offroad_steps: int  # before removal: offroad vehicle-steps
    raw_vehicle_steps: int
    sdc_lane_change: bool
    window: int = 0  # index of the window within its episode (generate_windows)
    network: RoadNetwork = dataclasses.field(repr=False, default=None)


@dataclasses.dataclass(frozen=True)
class WindowLog:
    """The 91 logged steps of one window of an episode (n objects).

    Attributes:
      x, y, yaw, vx, vy: `(n, 91)` float64 poses and velocities.
      valid: `(n, 91)` bool, with rejected tracks already cleared.
      size: `(n, 3)` length, width, height [m].
      sdc_lanes: `[91]` the SDC's lane id at each step (-1: none).
      start: the window's first step among the episode's recorded steps.
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    sdc_lanes: list
    start: int = 0


@dataclasses.dataclass(frozen=True)
class _Slots:
    """Which objects fill the object slots.

    Attributes:
      sl: `(m,)` object index per filled slot (modeled by id, then context).
      modeled: the SDC and up to 7 nearby tracks to be predicted.
      ids: `(n,)` object ids (distinct, drawn per window).
      near: the object of interest (at most one).
    """

    sl: np.ndarray
    modeled: list
    ids: np.ndarray
    near: list


def _select_slots(log: WindowLog, sdc: int, capacity: int, rng) -> _Slots:
    """Ranks the window's tracks into `capacity` object slots (one draw: ids)."""
    x, y, valid = log.x, log.y, log.valid
    n = len(x)
    alive = valid.any(1)
    cur = valid[:, 10]
    dist10 = np.hypot(x[:, 10] - x[sdc, 10], y[:, 10] - y[sdc, 10])
    dist_any = np.where(valid, np.hypot(x - x[sdc], y - y[sdc]), np.inf).min(1)
    moved = np.array(
        [
            np.ptp(x[i][valid[i]]) + np.ptp(y[i][valid[i]]) if valid[i].any() else 0.0
            for i in range(n)
        ]
    )
    cands = [i for i in range(n) if alive[i]]
    # modeled: SDC + up to 7 nearby tracks valid now and for most of the future
    modeled = [sdc]
    pool = sorted(
        [
            i
            for i in cands
            if i != sdc
            and cur[i]
            and valid[i, 10:].sum() >= 40
            and (moved[i] > 2.0 or dist10[i] < 25.0)
        ],
        key=lambda i: dist10[i],
    )
    modeled += pool[:7]
    context = sorted(
        [i for i in cands if i not in modeled],
        key=lambda i: (not cur[i], dist_any[i], -valid[i].sum()),
    )
    ids = rng.choice(np.arange(1, 10000), size=n, replace=False)
    modeled_sorted = sorted(modeled, key=lambda i: ids[i])
    slots = (modeled_sorted + context)[:capacity]
    # objects of interest: the nearest moving agent interacting with the SDC
    near = [i for i in pool if dist10[i] < 30.0][:1]
    return _Slots(np.array(slots, int), modeled, ids, near)


def _trajectories(cfg: SyntheticConfig, ep: SimulatedEpisode, log, sl) -> dict:
    """The log trajectory `(A, 91)` arrays of the slotted objects.

    Non-SDC x / y (and yaw) get `cfg.observation_noise` from a stream of their
    own; invalid steps and empty slots hold -1.
    """
    x, y, yaw, vx, vy, valid, size = (
        log.x,
        log.y,
        log.yaw,
        log.vx,
        log.vy,
        log.valid,
        log.size,
    )
    sdc, n = ep.sdc, len(log.x)
    A, T, m = cfg.max_num_objects, NUM_T, len(sl)

    def pad_f(a, fill=-1.0):
        out = np.full((A, T), fill, np.float32)
        out[:m] = a[sl]
        return out

    v = np.zeros((A, T), bool)
    v[:m] = valid[sl]
    xs, ys, yaws = x.copy(), y.copy(), yaw.copy()
    if cfg.observation_noise > 0:
        nrng = np.random.default_rng(
            np.random.SeedSequence(
                [splits.get_split(ep.key.split).seed, ep.key.index, 99]
            )
        )
        noise = nrng.normal(0, cfg.observation_noise, (2,) + x.shape)
        noise[:, sdc] = 0.0
        xs = xs + noise[0]
        ys = ys + noise[1]
        yaws = yaws + noise[0] / 5.0 * (np.arange(n) != sdc)[:, None]
    yaws = wrap(yaws)
    traj = dict(
        x=pad_f(xs),
        y=pad_f(ys),
        z=pad_f(np.zeros_like(x)),
        vel_x=pad_f(vx),
        vel_y=pad_f(vy),
        yaw=pad_f(yaws),
    )
    for k in traj:
        traj[k] = np.where(v, traj[k], np.float32(-1.0))
    traj["valid"] = v
    ts = np.broadcast_to(
        (np.arange(T) * datatypes.TIMESTEP_MICROS_INTERVAL).astype(np.int32), (A, T)
    )
    traj["timestamp_micros"] = np.where(v, ts, np.int32(-1)).astype(np.int32)
    ever = v.any(1)
    for k, col in (("length", 0), ("width", 1), ("height", 2)):
        a = np.full((A, T), -1.0, np.float32)
        a[:m] = size[sl, col][:, None]
        a[~ever] = -1.0
        traj[k] = a
    return traj


def _metadata(capacity: int, slots: _Slots, otype, sdc: int, ever) -> dict:
    """Object metadata `(A,)` arrays of the slotted objects."""
    A, sl = capacity, slots.sl
    m = len(sl)
    meta = dict(
        ids=np.full(A, -1, np.int32),
        object_types=np.zeros(A, np.int32),
        is_sdc=np.zeros(A, bool),
        is_modeled=np.zeros(A, bool),
        is_valid=np.zeros(A, bool),
        objects_of_interest=np.zeros(A, bool),
        is_controlled=np.zeros(A, bool),
    )
    meta["ids"][:m] = slots.ids[sl]
    meta["object_types"][:m] = otype[sl]
    meta["is_sdc"][:m] = sl == sdc
    meta["is_modeled"][:m] = np.isin(sl, slots.modeled)
    meta["is_valid"][:m] = ever[:m]
    meta["objects_of_interest"][:m] = np.isin(sl, slots.near)
    return meta


def _lights(cfg: SyntheticConfig, net: RoadNetwork, start: int) -> dict:
    """Traffic-light `(L, 91)` arrays: the first `L` lights' states in the window."""
    L, T = cfg.num_traffic_lights, NUM_T
    tl = dict(
        x=np.full((L, T), -1.0, np.float32),
        y=np.full((L, T), -1.0, np.float32),
        z=np.full((L, T), -1.0, np.float32),
        state=np.zeros((L, T), np.int32),
        lane_ids=np.full((L, T), -1, np.int32),
        valid=np.zeros((L, T), bool),
    )
    times = (np.arange(T) + start) * traffic.DT
    for k, light in enumerate(net.lights[:L]):
        tl["x"][k], tl["y"][k], tl["z"][k] = light["xy"][0], light["xy"][1], 0.0
        tl["state"][k] = [
            traffic.light_state(net.signal, light["group"], t) for t in times
        ]
        tl["lane_ids"][k] = light["lane"]
        tl["valid"][k] = True
    return tl


def _paths(cfg: SyntheticConfig, ep: SimulatedEpisode, log: WindowLog) -> dict:
    """The SDC's candidate routes `(P, Q)` (`expert.build_paths`), or all invalid."""
    P, Q, T = cfg.num_paths, cfg.points_per_path, NUM_T
    if not cfg.include_sdc_paths:
        return expert.build_paths(
            ep.net, [], np.zeros(2), np.zeros((T, 2)), np.zeros(T, bool), P, Q
        )
    x, y, sdc = log.x, log.y, ep.sdc
    lane0 = log.sdc_lanes[0]
    ln0 = ep.net.lane(lane0)
    starts = [lane0] + [t for t in (ln0.left, ln0.right) if t >= 0]
    return expert.build_paths(
        ep.net,
        starts,
        np.array([x[sdc, 0], y[sdc, 0]]),
        np.stack([x[sdc], y[sdc]], -1),
        log.valid[sdc],
        P,
        Q,
        route_lanes=list(ep.sim.route[sdc].lanes) + list(log.sdc_lanes),
    )


def assemble(
    cfg: SyntheticConfig,
    ep: SimulatedEpisode,
    log: WindowLog,
    rg: dict,
    rng: np.random.Generator,
):
    """One window as a flat dict of arrays and its `ScenarioInfo`.

    Args:
      cfg: capacities (A objects, L lights, P x Q paths) and options.
      ep: the simulated episode the window is cut from.
      log: the window's tracks.
      rg: its roadgraph (`roadgraph.build_roadgraph`), used as is.
      rng: the window's generator (draws the object ids).

    Returns:
      `(flat, info)`: `flat` = `dict(log, meta, roadgraph, lights, paths,
      scenario_id)` (`state_from_flat`'s input); `info.attempts` is 1 and the
      drop counts 0 (the caller sets them).
    """
    sdc = ep.sdc
    slots = _select_slots(log, sdc, cfg.max_num_objects, rng)
    traj = _trajectories(cfg, ep, log, slots.sl)
    v = traj["valid"]
    ever = v.any(1)
    meta = _metadata(cfg.max_num_objects, slots, np.array(ep.sim.otype), sdc, ever)
    sid = splits.scenario_id(ep.key.split, ep.key.index)
    flat = dict(
        log={k: traj[k] for k in traj},
        meta=meta,
        roadgraph=rg,
        lights=_lights(cfg, ep.net, log.start),
        paths=_paths(cfg, ep, log),
        scenario_id=datatypes.encode_scenario_id(sid),
    )
    sdc_slot = int(np.nonzero(slots.sl == sdc)[0][0])
    intent = evaluation.intention_class(
        np.stack([traj["x"][sdc_slot], traj["y"][sdc_slot]], -1),
        traj["yaw"][sdc_slot],
        v[sdc_slot],
    )
    info = ScenarioInfo(
        split=ep.key.split,
        index=int(ep.key.index),
        scenario_id=sid,
        layout=ep.layout,
        movement=ep.movement,
        intention=int(intent),
        intention_name=evaluation.INTENTION_CLASSES[intent],
        attempts=1,
        num_objects=int(ever.sum()),
        dropped_overlap=0,
        dropped_offroad=0,
        raw_vehicle_offroad_steps=0,
        raw_vehicle_steps=0,
        sdc_lane_change=bool(ep.lane_change),
        network=ep.net,
    )
    return flat, info


def state_from_flat(
    flat: dict, timestep: int = datatypes.CURRENT_INDEX
) -> datatypes.SimulatorState:
    """Builds a `SimulatorState` (any leading batch dims) from `generate_flat` arrays.

    The sim trajectory equals the log up to `timestep` and holds sentinels after.
    """
    log = flat["log"]
    T = log["x"].shape[-1]
    keep = np.arange(T) <= timestep
    sim = {}
    for k, a in log.items():
        if k == "valid":
            sim[k] = a & keep
        else:
            sim[k] = np.where(keep, a, np.asarray(-1, a.dtype))
    batch = log["x"].shape[:-2]
    j = lambda d: {k: jnp.asarray(v) for k, v in d.items()}  # noqa: E731
    return datatypes.SimulatorState(
        sim_trajectory=datatypes.Trajectory(**j(sim)),
        log_trajectory=datatypes.Trajectory(**j(log)),
        log_traffic_light=datatypes.TrafficLights(**j(flat["lights"])),
        object_metadata=datatypes.ObjectMetadata(**j(flat["meta"])),
        roadgraph_points=datatypes.RoadgraphPoints(**j(flat["roadgraph"])),
        sdc_paths=datatypes.Paths(**j(flat["paths"])),
        timestep=jnp.full(batch, timestep, jnp.int32),
        scenario_id=jnp.asarray(flat["scenario_id"], jnp.uint8),
    )


def stack_flat(flats: list) -> dict:
    """Stacks `generate_flat` dicts along a new leading axis."""
    out = {}
    for key, val in flats[0].items():
        if isinstance(val, dict):
            out[key] = {k: np.stack([f[key][k] for f in flats]) for k in val}
        else:
            out[key] = np.stack([f[key] for f in flats])
    return out
