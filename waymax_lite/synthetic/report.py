"""Checks of the generated data itself, and writing splits as shards."""

from __future__ import annotations

import collections
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from waymax_lite import datatypes, evaluation, metrics
from waymax_lite.synthetic import scenario
from waymax_lite.synthetic.assemble import stack_flat, state_from_flat
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.layouts import LAYOUTS

T_EVAL = np.arange(datatypes.CURRENT_INDEX, datatypes.NUM_TIMESTEPS - 1)  # 10..89


@jax.jit
def _log_checks(state: datatypes.SimulatorState):
    """Per-step SDC overlap / offroad and every object's offroad on the LOG.

    Returns `(sdc_overlap (80,), sdc_offroad (80,), offroad (80, A))`.
    """

    def one(t):
        s = state.replace(sim_trajectory=state.log_trajectory, timestep=t)
        return (
            metrics.sdc_overlap(s).value,
            metrics.sdc_offroad(s, s.roadgraph_points).value,
            metrics.offroad(s).value,
        )

    return jax.vmap(one)(jnp.asarray(T_EVAL, jnp.int32))


def check_scenario(state: datatypes.SimulatorState) -> dict:
    """waymax_lite metrics on the logged trajectories of one unbatched state."""
    ov, off, off_all = jax.device_get(_log_checks(state))
    log = jax.device_get(state.log_trajectory)
    meta = jax.device_get(state.object_metadata)
    valid = np.asarray(log.valid)[:, T_EVAL].T  # (80, A)
    veh = (np.asarray(meta.object_types) == 1) & ~np.asarray(meta.is_sdc)
    m = valid & veh[None]
    # kinematics from the log (valid consecutive steps)
    speed = np.hypot(log.vel_x, log.vel_y)
    ok = log.valid[:, 1:] & log.valid[:, :-1]
    acc = np.diff(speed, axis=1) / datatypes.DT
    sdc = int(np.argmax(meta.is_sdc))
    return dict(
        sdc_overlap=bool(ov.any()),
        sdc_offroad=bool(off.any()),
        veh_offroad_steps=int((off_all.astype(bool) & m).sum()),
        veh_steps=int(m.sum()),
        sdc_speed_max=float(speed[sdc][log.valid[sdc]].max()),
        sdc_acc=acc[sdc][ok[sdc]],
        veh_speed=speed[veh][log.valid[veh]],
        veh_acc=acc[veh][ok[veh]],
    )


def run_report(
    num: int = 1000,
    split: str = "synthetic-val",
    config=None,
    start: int = 0,
    verbose: bool = True,
) -> dict:
    """Generates `num` scenes of `split` and summarises the data checks."""
    config = config or SyntheticConfig()
    lay, intent, move = (
        collections.Counter(),
        collections.Counter(),
        collections.Counter(),
    )
    n_ov = n_off = veh_off = veh_steps = 0
    raw_off = raw_steps = dropped_ov = dropped_off = retries = lc = 0
    sdc_acc, veh_speed, veh_acc, sdc_vmax = [], [], [], []
    gen_time = 0.0
    t0 = time.time()
    for k in range(start, start + num):
        t1 = time.process_time()
        state, info = scenario.generate_scenario(split, k, config)
        gen_time += time.process_time() - t1
        c = check_scenario(state)
        lay[info.layout] += 1
        intent[info.intention_name] += 1
        move[
            info.movement if not info.movement.startswith("ring") else "roundabout"
        ] += 1
        n_ov += c["sdc_overlap"]
        n_off += c["sdc_offroad"]
        veh_off += c["veh_offroad_steps"]
        veh_steps += c["veh_steps"]
        raw_off += info.raw_vehicle_offroad_steps
        raw_steps += info.raw_vehicle_steps
        dropped_ov += info.dropped_overlap
        dropped_off += info.dropped_offroad
        retries += info.attempts - 1
        lc += info.sdc_lane_change
        sdc_acc.append(c["sdc_acc"])
        veh_speed.append(c["veh_speed"])
        veh_acc.append(c["veh_acc"])
        sdc_vmax.append(c["sdc_speed_max"])
        if verbose and (k - start + 1) % 100 == 0:
            print(
                f"  {k - start + 1}/{num} scenes ({time.time() - t0:.0f} s)", flush=True
            )
    sdc_acc = np.concatenate(sdc_acc)
    veh_speed = np.concatenate(veh_speed)
    veh_acc = np.concatenate(veh_acc)

    def pct(a, qs=(0.1, 1, 50, 99, 99.9)):
        return (
            {f"p{q:g}": round(float(np.percentile(a, q)), 3) for q in qs}
            if len(a)
            else {}
        )

    out = dict(
        split=split,
        num=num,
        start=start,
        layouts={k: lay[k] for k in LAYOUTS},
        intentions={k: intent[k] for k in evaluation.INTENTION_CLASSES},
        planned_movements=dict(sorted(move.items())),
        sdc_overlap_rate=n_ov / num,
        sdc_offroad_rate=n_off / num,
        sdc_clean_rate=1.0 - (n_ov + n_off) / num,
        vehicle_offroad_rate=veh_off / max(veh_steps, 1),
        vehicle_steps=veh_steps,
        raw_vehicle_offroad_rate=raw_off / max(raw_steps, 1),
        dropped_overlap_tracks=dropped_ov,
        dropped_offroad_tracks=dropped_off,
        retried_attempts=retries,
        sdc_lane_change_intents=lc,
        sdc_speed_max=round(float(np.max(sdc_vmax)), 2),
        sdc_accel=pct(sdc_acc),
        vehicle_speed=pct(veh_speed),
        vehicle_accel=pct(veh_acc),
        gen_cpu_s_per_scene=round(gen_time / num, 4),
        wall_s=round(time.time() - t0, 1),
    )
    return out


def format_report(r: dict) -> str:
    lines = [
        f"synthetic data report: {r['num']} scenes of {r['split']} (from {r['start']})"
    ]
    n = r["num"]
    lines.append(
        "layouts:    "
        + ", ".join(f"{k} {v} ({100 * v / n:.1f}%)" for k, v in r["layouts"].items())
    )
    lines.append(
        "intentions: "
        + ", ".join(f"{k} {v} ({100 * v / n:.1f}%)" for k, v in r["intentions"].items())
    )
    lines.append(
        "planned SDC movements: "
        + ", ".join(f"{k} {v}" for k, v in r["planned_movements"].items())
    )
    ov, off, ok = (
        100 * r[k] for k in ("sdc_overlap_rate", "sdc_offroad_rate", "sdc_clean_rate")
    )
    lines.append(
        f"SDC on the log (t=10..89): overlap {ov:.2f}% of scenes, "
        f"offroad {off:.2f}%, clean {ok:.2f}%"
    )
    vo, raw = 100 * r["vehicle_offroad_rate"], 100 * r["raw_vehicle_offroad_rate"]
    lines.append(
        f"other vehicles offroad: {vo:.3f}% of {r['vehicle_steps']} object-steps "
        f"(before removal of offroad tracks: {raw:.3f}%)"
    )
    lines.append(
        f"tracks removed: {r['dropped_overlap_tracks']} for overlaps, "
        f"{r['dropped_offroad_tracks']} for offroad; {r['retried_attempts']} "
        f"re-drawn scenes; SDC lane-change intents {r['sdc_lane_change_intents']}"
    )
    lines.append(f"SDC max speed {r['sdc_speed_max']} m/s; SDC accel {r['sdc_accel']}")
    lines.append(f"vehicle speed {r['vehicle_speed']}")
    lines.append(f"vehicle accel {r['vehicle_accel']}")
    ms = r["gen_cpu_s_per_scene"] * 1000
    lines.append(f"generation: {ms:.0f} ms CPU per scene; wall {r['wall_s']} s")
    return "\n".join(lines)


def write_split(path: str, split: str, indices, config=None, shard_size: int = 100):
    """Writes scenes of `split` as `waymax_lite.io` shards `path/<split>-00000.npz`.

    Extra arrays per scene: `index`, `layout` (index into `LAYOUTS`), `intention`.
    Returns the list of files written.
    """
    from waymax_lite.io import shards

    config = config or SyntheticConfig()
    os.makedirs(path, exist_ok=True)
    indices = list(indices)
    files = []
    for n, lo in enumerate(range(0, len(indices), shard_size)):
        chunk = indices[lo : lo + shard_size]
        res = [scenario.generate_flat(split, k, config) for k in chunk]
        flats, infos = [r[0] for r in res], [r[1] for r in res]
        state = jax.tree.map(np.asarray, state_from_flat(stack_flat(list(flats))))
        extra = dict(
            index=np.array([i.index for i in infos], np.int64),
            layout=np.array([LAYOUTS.index(i.layout) for i in infos], np.int32),
            intention=np.array([i.intention for i in infos], np.int32),
        )
        f = os.path.join(path, f"{split}-{n:05d}.npz")
        shards.write_shard(f, state, extra)
        files.append(f)
    with open(os.path.join(path, f"{split}.json"), "w") as fh:
        json.dump(
            dict(
                split=split,
                indices=[int(i) for i in indices],
                files=[os.path.basename(f) for f in files],
                config=repr(config),
            ),
            fh,
        )
    return files
