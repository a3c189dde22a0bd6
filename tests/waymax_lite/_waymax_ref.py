"""`compat="waymax"` against real Waymax rollouts of the shared tf.Example scene.

The figures in `../shared/data/waymax_ref/waymax_rollouts_a_b.npz` are what
Waymax produced on `../shared/data/womd/motion_data_one_example.tfrecord`
(its README gives the set-up): a constant-speed SDC stepped through the bicycle
model, every other object (a) replaying its log, (b) under IDM. `run_case`
rolls the same scene out here, `compare` measures the differences per step.

    python tests/waymax_lite/_waymax_ref.py [--case a|b] [--steps]

prints, per case, the max position error after one step, the share of objects
within 0.5 m at t = 90, the validity and SDC-flag mismatches (and with
`--steps` the per-step error growth).
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import numpy as np

from waymax_lite import io, rollout, runner

ROOT = pathlib.Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data"
EXAMPLE = SHARED / "womd" / "motion_data_one_example.tfrecord"
REFERENCE = SHARED / "waymax_ref" / "waymax_rollouts_a_b.npz"
CASES = {
    "a": ("a_constspeed_sdc__log_playback_others", "log"),
    "b": ("b_constspeed_sdc__idm_others", "idm"),
}
FIELDS = ("x", "y", "yaw", "vel_x", "vel_y", "valid")
FIRST = 11  # the first simulated step


def reference(case: str) -> dict[str, np.ndarray]:
    """Waymax's arrays of one case: FIELDS `(128, 91)`, overlap / offroad `(81,)`."""
    prefix = CASES[case][0]
    with np.load(REFERENCE) as d:
        out = {k: d[f"{prefix}__{k}"] for k in FIELDS}
        out["overlap"] = d[f"{prefix}__sdc_overlap_t10_to_t90"].astype(bool)
        out["offroad"] = d[f"{prefix}__sdc_offroad_t10_to_t90"].astype(bool)
    return out


_RUNS: dict = {}


def run_case(case: str) -> dict[str, np.ndarray]:
    """Our `compat="waymax"` rollout of the shared scene, as `reference` lays it
    out (the final state's sim trajectory and the SDC flags t = 10..90)."""
    if case in _RUNS:
        return _RUNS[case]
    state = next(io.load_womd(EXAMPLE))
    state = jax.tree.map(jax.numpy.asarray, state)
    cfg = rollout.RolloutConfig(agents=CASES[case][1], compat="waymax")
    actor = runner.builtin_sdc_actor("constant_velocity")
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg, rng=jax.random.key(0)))(
        state
    )
    sim = out.final_state.sim_trajectory
    res = {k: np.asarray(getattr(sim, k)) for k in FIELDS}
    res["overlap"] = np.asarray(out.metrics.overlap)
    res["offroad"] = np.asarray(out.metrics.offroad)
    res["sdc"] = int(np.argmax(np.asarray(state.object_metadata.is_sdc)))
    _RUNS[case] = res
    return res


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def compare(ours: dict, ref: dict) -> dict[str, np.ndarray]:
    """Per-step differences, steps t = 11..90 on the leading axis.

    Returns:
      `pos_max`, `yaw_max`, `vel_max` `(80,)` (over objects valid in both),
      `within_05` `(80,)` share of the objects valid in both within 0.5 m,
      `pos_err` `(128, 80)` (nan where not valid in both),
      `valid_mismatch` `(80,)` counts, `overlap_mismatch`, `offroad_mismatch`
      `(81,)` bool (t = 10..90).
    """
    sl = slice(FIRST, None)
    both = ours["valid"][:, sl] & ref["valid"][:, sl]
    pos = np.hypot(
        ours["x"][:, sl] - ref["x"][:, sl], ours["y"][:, sl] - ref["y"][:, sl]
    )
    yaw = np.abs(_wrap(ours["yaw"][:, sl].astype(np.float64) - ref["yaw"][:, sl]))
    vel = np.hypot(
        ours["vel_x"][:, sl] - ref["vel_x"][:, sl],
        ours["vel_y"][:, sl] - ref["vel_y"][:, sl],
    )
    masked = lambda a: np.where(both, a, np.nan)  # noqa: E731
    with np.errstate(invalid="ignore"):
        return {
            "pos_err": masked(pos),
            "pos_max": np.nanmax(masked(pos), 0, initial=0.0),
            "yaw_max": np.nanmax(masked(yaw), 0, initial=0.0),
            "vel_max": np.nanmax(masked(vel), 0, initial=0.0),
            "within_05": ((pos <= 0.5) & both).sum(0) / np.maximum(both.sum(0), 1),
            "valid_mismatch": (ours["valid"][:, sl] != ref["valid"][:, sl]).sum(0),
            "overlap_mismatch": ours["overlap"] != ref["overlap"],
            "offroad_mismatch": ours["offroad"] != ref["offroad"],
        }


def summary(case: str) -> dict[str, float]:
    c = compare(run_case(case), reference(case))
    return {
        "max_err_after_1_step_m": float(c["pos_max"][0]),
        "max_yaw_err_after_1_step": float(c["yaw_max"][0]),
        "share_within_0.5m_t90": float(c["within_05"][-1]),
        "max_err_t90_m": float(c["pos_max"][-1]),
        "valid_mismatches": int(c["valid_mismatch"].sum()),
        "overlap_flag_mismatches": int(c["overlap_mismatch"].sum()),
        "offroad_flag_mismatches": int(c["offroad_mismatch"].sum()),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", choices=sorted(CASES), nargs="*", default=sorted(CASES))
    p.add_argument("--steps", action="store_true", help="per-step error growth")
    args = p.parse_args(argv)
    for case in args.case:
        print(f"case {case} ({CASES[case][0]}):")
        for k, v in summary(case).items():
            print(f"  {k}: {v:.6g}")
        if args.steps:
            c = compare(run_case(case), reference(case))
            print("  t   max_pos_err   max_yaw_err   within_0.5m  valid_mism")
            for i in range(len(c["pos_max"])):
                print(
                    f"  {FIRST + i:2d}  {c['pos_max'][i]:11.3e}   "
                    f"{c['yaw_max'][i]:11.3e}   {c['within_05'][i]:9.3f}   "
                    f"{int(c['valid_mismatch'][i]):5d}"
                )


if __name__ == "__main__":
    main()
