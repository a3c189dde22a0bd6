"""Open-loop probes of a trained policy's plans at the logged current step.

For each scene (t = 10) it plans from the logged state and from the same state
seen 1 m to the side (`augment.apply_perturbation`, +-1 m across, alternating),
and reports, as medians over scenes:
  * recovery: distance at 1 / 3 / 5 s between the shifted plan (back in the
    original frame) and the unshifted plan, and the fraction of the 1 m offset
    that remains at 3 s (0 = fully recovered, 1 = runs parallel);
  * speed: the plan's mean speed over 8 s divided by the log's (episodes where
    the log moves at least 2 m/s on average);
  * smoothness: RMS jerk [m/s^3] and RMS curvature change [1/m^2] of the
    selected plan and of the logged future.

Prints one JSON object.

Usage: python bench/probe_plans.py --checkpoint checkpoints/carplan_cpu
       [--data synthetic-dev] [--num 128]
"""

from __future__ import annotations

import argparse
import json
import platform

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import evaluation, features, policy
from carplan_jax.features import reference_lines
from carplan_jax.training import augment
from waymax_lite import datatypes, synthetic

DT = datatypes.DT


def _jerk_curv(xy: np.ndarray) -> tuple[float, float]:
    v = np.diff(xy, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    speed = np.linalg.norm(v, axis=-1)
    head = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    ds = np.maximum(speed * DT, 1e-3)
    curv = np.diff(head) / ds[1:]
    moving = speed[1:] > 1.0
    dcurv = np.diff(curv) / ds[2:]
    dc = dcurv[moving[1:]] if moving[1:].any() else np.zeros(1)
    return float(np.sqrt(np.mean(j**2))), float(np.sqrt(np.mean(dc**2)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="checkpoints/carplan_cpu")
    ap.add_argument("--data", default="synthetic-dev")
    ap.add_argument("--num", type=int, default=128)
    args = ap.parse_args()

    params, cfg = evaluation.load_checkpoint(args.checkpoint)
    fc = cfg.features
    item_fn = jax.jit(lambda s, r: features.build_batch_item(s, r, fc))
    plan_fn = jax.jit(lambda p, f: policy.select(policy.plan(p, f, cfg)))
    shift_fn = jax.jit(
        lambda b, y: augment.apply_perturbation(
            b, jnp.array([0.0, 1.0, 0.0]) * y, 0.0, 0.0, 0.0, cfg
        )
    )
    rec = {1: [], 3: [], 5: []}
    keep3, speed_ratio = [], []
    jerk_p, jerk_l, dcurv_p, dcurv_l = [], [], [], []
    for k in range(args.num):
        st, _ = synthetic.generate_scenario(args.data, k, synthetic.SyntheticConfig())
        rl = reference_lines.build_reference_lines(st, fc)
        item = item_fn(st, rl)
        tg = item.targets
        if not bool(np.asarray(tg.av_future_valid).all()):
            continue
        base = np.asarray(plan_fn(params, item.features))
        side = 1.0 if k % 2 == 0 else -1.0
        shifted = shift_fn(item, side)
        sp = np.asarray(plan_fn(params, shifted.features))
        # back to the original frame: the shifted AV sits at (0, side)
        sp_xy = sp[:, :2] + np.array([0.0, side])
        if float(item.features.av_state[3]) >= 1.0:
            for s in rec:
                i = 10 * s - 1
                rec[s].append(float(np.linalg.norm(sp_xy[i] - base[i, :2])))
            keep3.append(float(side * (sp_xy[29, 1] - base[29, 1])))
        log_xy = np.asarray(tg.av_future[:, :2])
        log_speed = np.linalg.norm(np.diff(log_xy, axis=0), axis=-1).mean() / DT
        if log_speed >= 2.0:
            plan_speed = (
                np.linalg.norm(np.diff(base[:, :2], axis=0), axis=-1).mean() / DT
            )
            speed_ratio.append(plan_speed / log_speed)
        jp, cp = _jerk_curv(np.concatenate([np.zeros((1, 2)), base[:, :2]]))
        jl, cl = _jerk_curv(np.concatenate([np.zeros((1, 2)), log_xy]))
        jerk_p.append(jp)
        jerk_l.append(jl)
        dcurv_p.append(cp)
        dcurv_l.append(cl)
    med = lambda x: float(np.median(x)) if x else None
    print(
        json.dumps(
            {
                "checkpoint": args.checkpoint,
                "data": args.data,
                "scenes": len(jerk_p),
                "recovery_dist_m": {f"{s}s": med(v) for s, v in rec.items()},
                "recovery_offset_kept_3s": med(keep3),
                "speed_ratio_plan_over_log": med(speed_ratio),
                "rms_jerk_plan": med(jerk_p),
                "rms_jerk_log": med(jerk_l),
                "rms_curvature_change_plan": med(dcurv_p),
                "rms_curvature_change_log": med(dcurv_l),
                "machine": platform.processor() or platform.machine(),
                "jax": jax.__version__,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
