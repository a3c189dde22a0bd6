"""Mutation check: does the test suite catch deliberate bugs? Table + JSON out.

Each mutation is (file, exact old snippet, new snippet, test files[, -k filter]).
The repository is copied once to a temporary directory (the working tree is never
touched); for each mutation the snippet is replaced in the copy, only the listed
test files run there (`-x -q -p no:cacheprovider`, JAX_PLATFORMS=cpu), and the
file is restored. Status: `caught` (pytest reported failing tests, exit code 1),
`missed` (the tests passed), `error` (any other exit code: collection errors and
the like are not counted as caught). A snippet that does not occur exactly once
stops the script before anything runs, so a stale list cannot pass silently.

  python bench/mutation_check.py                       # all, one at a time
  python bench/mutation_check.py --only route_flat_weights --json out.json
  python bench/mutation_check.py --baseline            # unmutated run first

Not collected by pytest (the file name does not start with test_). It is CPU
heavy: each mutation runs its test files (tens of seconds to minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]
    k: str | None = None  # optional pytest -k filter (keeps the run short)
    why: str = ""


CJ = "tests/carplan_jax/"
WL = "tests/waymax_lite/"

MUTATIONS = [
    # --- map, DPE and routing paths -------------------------------------------
    Mutation(
        "route_flat_weights",
        "carplan_jax/model/moe.py",
        "        weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-9)"
        "\n",
        "        weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-9)"
        "\n        weights = jnp.full_like(weights, 1.0 / top_k)\n",
        (CJ + "test_model.py", CJ + "test_losses.py", CJ + "test_values.py"),
        k="route or moe",
        why="top-K weights a flat 1/K after renormalisation",
    ),
    Mutation(
        "plan_loss_mode0",
        "carplan_jax/training/losses.py",
        "    pred = ex.traj_raw[b, r_star, k_star]",
        "    pred = ex.traj_raw[b, r_star, 0]",
        (CJ + "test_losses.py", CJ + "test_policy.py", CJ + "test_values.py"),
        k="plan_loss or loss",
        why="the plan loss regresses mode 0 instead of k*",
    ),
    Mutation(
        "z_stretch_1",
        "waymax_lite/metrics.py",
        "Z_STRETCH = 2.0",
        "Z_STRETCH = 1.0",
        (WL + "test_metrics.py",),
        why="offroad nearest-edge z stretch 1 instead of 2",
    ),
    # --- routing / losses ------------------------------------------------------
    Mutation(
        "balance_p_ignores_mask",
        "carplan_jax/model/moe.py",
        "    p = (probs * w).reshape(-1, e).sum(0) / t",
        "    p = probs.reshape(-1, e).mean(0)",
        (CJ + "test_model.py", CJ + "test_values.py"),
        k="balance",
        why="balance loss probability term averages masked tokens too",
    ),
    Mutation(
        "route_no_renorm",
        "carplan_jax/model/moe.py",
        "    if norm_topk:\n        weights = weights /",
        "    if not norm_topk:\n        weights = weights /",
        (CJ + "test_model.py", CJ + "test_values.py"),
        k="route or moe",
        why="norm_topk inverted",
    ),
    Mutation(
        "total_drops_w_cls",
        "carplan_jax/training/losses.py",
        "        + lc.w_cls * l_cls\n",
        "        + l_cls\n",
        (CJ + "test_losses.py", CJ + "test_values.py"),
        k="plan_loss_regresses",
        why="the total ignores the cls weight",
    ),
    Mutation(
        "target_bin_off",
        "carplan_jax/training/losses.py",
        "    bin_len = fc.ref_points * fc.ref_spacing / k\n",
        "    bin_len = fc.ref_points * fc.ref_spacing / (k + 1)\n",
        (CJ + "test_losses.py", CJ + "test_values.py"),
        k="target_mode",
        why="PLUTO's target-mode bin length",
    ),
    # --- policy / open-loop metrics -------------------------------------------
    Mutation(
        "to_global_no_yaw",
        "carplan_jax/policy.py",
        "        head = geometry.wrap_angle(traj[..., 2] + yaw)",
        "        head = geometry.wrap_angle(traj[..., 2])",
        (CJ + "test_policy.py", CJ + "test_values.py"),
        k="to_global",
        why="to_global leaves the heading in the AV frame",
    ),
    Mutation(
        "fde_last_step",
        "carplan_jax/training/task.py",
        "    fde = jnp.take_along_axis(err, last[:, None], -1)[:, 0]",
        "    fde = err[:, -1]",
        (CJ + "test_values.py",),
        k="open_loop",
        why="FDE at the last step even when it is invalid",
    ),
    # --- features ----------------------------------------------------------------
    Mutation(
        "history_off_by_one",
        "carplan_jax/features/build.py",
        "        a = _pad_front(a, num - 1, fill)\n"
        "        return jax.lax.dynamic_slice_in_dim(a, t, num, axis=-1)",
        "        a = _pad_front(a, num - 1, fill)\n"
        "        return jax.lax.dynamic_slice_in_dim(a, t + 1, num, axis=-1)",
        (CJ + "test_features.py",),
        why="agent history shifted one step into the future",
    ),
    # --- metrics / geometry ------------------------------------------------------
    Mutation(
        "offroad_all_corners",
        "waymax_lite/metrics.py",
        "    return jnp.any(dist.reshape(n, 4) > 0, axis=-1), has_edges",
        "    return jnp.all(dist.reshape(n, 4) > 0, axis=-1), has_edges",
        (WL + "test_metrics.py",),
        k="offroad",
        why="offroad only when every corner is off-road",
    ),
    Mutation(
        "sat_touching_overlaps",
        "waymax_lite/geometry.py",
        "    return jnp.all(overlap > 0, axis=-1)",
        "    return jnp.all(overlap >= 0, axis=-1)",
        (WL + "test_geometry.py",),
        why="touching boxes count as overlapping",
    ),
    Mutation(
        "sat_own_axes_only",
        "waymax_lite/geometry.py",
        "    axes = jnp.concatenate([axes_a, axes_b], axis=-2)  # (..., 4, 2)\n"
        "    # (..., 4 axes, 4 corners)",
        "    axes = jnp.concatenate([axes_a, axes_a], axis=-2)  # (..., 4, 2)\n"
        "    # (..., 4 axes, 4 corners)",
        (WL + "test_geometry.py",),
        why="SAT tests only box a's axes",
    ),
    # --- dynamics / IDM ----------------------------------------------------------
    Mutation(
        "bicycle_no_accel_in_y",
        "waymax_lite/dynamics.py",
        "        y = trajectory.y + trajectory.vel_y * dt + 0.5 * accel * sin * dt**2",
        "        y = trajectory.y + trajectory.vel_y * dt",
        (WL + "test_dynamics.py",),
        k="bicycle",
        why="bicycle forward step drops the acceleration term in y",
    ),
    Mutation(
        "idm_gap_linear",
        "waymax_lite/agents.py",
        "(s_star / gap) ** 2",
        "(s_star / gap) ** 1",
        (WL + "test_agents.py",),
        k="idm",
        why="IDM interaction term linear instead of squared",
    ),
    Mutation(
        "idm_sqrt_ab",
        "waymax_lite/agents.py",
        "        + speed * (speed - lead_vel) / (2.0 * jnp.sqrt(a * b)),",
        "        + speed * (speed - lead_vel) / jnp.sqrt(a * b),",
        (WL + "test_agents.py",),
        k="idm",
        why="IDM desired gap without the factor 2",
    ),
    # --- evaluation aggregation -------------------------------------------------
    Mutation(
        "ar_ignores_offroad",
        "waymax_lite/evaluation.py",
        "    clean = ~(collided | offroaded)",
        "    clean = ~collided",
        (WL + "test_evaluation.py", WL + "test_runner.py"),
        why="AR counts off-road episodes as clean",
    ),
    Mutation(
        "mar_episode_mean",
        "waymax_lite/evaluation.py",
        '    out[MAR_KEY] = out["class_mean"][AR_MEAN_KEY]',
        "    out[MAR_KEY] = out[AR_MEAN_KEY]",
        (WL + "test_evaluation.py",),
        why="mAR as the episode mean, not the class mean",
    ),
    Mutation(
        "runner_batch_order",
        "waymax_lite/runner.py",
        "np.asarray(x)[:n], out.metrics)",
        "np.asarray(x)[:n][::-1], out.metrics)",
        (WL + "test_runner.py",),
        why="per-step metrics of a batch in reverse scenario order",
    ),
    # --- pinned behaviours ------------------------------------------------------
    Mutation(
        "agent_heading_unwrapped",
        "carplan_jax/features/build.py",
        '    a_yaw = geometry.wrap_angle(hist["yaw"][sel_c] - yaw0)',
        '    a_yaw = hist["yaw"][sel_c] - yaw0',
        (CJ + "test_pins.py",),
        k="relative_heading",
        why="agents' relative headings not wrapped to [-pi, pi)",
    ),
    Mutation(
        "balance_no_router_grad",
        "carplan_jax/model/moe.py",
        "    p = (probs * w).reshape(-1, e).sum(0) / t",
        "    p = jax.lax.stop_gradient(probs * w).reshape(-1, e).sum(0) / t",
        (CJ + "test_pins.py",),
        k="balance",
        why="the balance loss gives the router logits no gradient",
    ),
    Mutation(
        "straight_class_or_zero",
        "waymax_lite/evaluation.py",
        '    out["per_class"] = per_class\n',
        '    per_class["straight_"]["OR"] = 0.0\n    out["per_class"] = per_class\n',
        (WL + "test_evaluation.py",),
        k="aggregate",
        why="the straight class's OR zeroed in the per-class aggregation",
    ),
    Mutation(
        "capacity_ignores_current",
        "waymax_lite/io/_common.py",
        "    klass = np.where(is_sdc, 0, np.where(priority, 1, np.where(now_valid, 2, 3)))",  # noqa: E501
        "    klass = np.where(is_sdc, 0, np.where(priority, 1, 2))",
        (WL + "test_fidelity.py",),
        k="capacity",
        why="capacity selection ranks current tracks with past / future ones",
    ),
    Mutation(
        "waymax_log_controlled",
        "waymax_lite/rollout.py",
        "        return _agents.log_playback_actor(_agents.no_object_mask)",
        "        return _agents.log_playback_actor(_agents.non_sdc_mask)",
        (WL + "test_fidelity.py", WL + "test_waymax_reference.py"),
        k="leaves or case_a",
        why="compat=waymax replayed objects controlled: they stay valid past their log",
    ),
    # --- checkpointing -----------------------------------------------------------
    Mutation(
        "ckpt_drops_opt_state",
        "carplan_jax/checkpointing.py",
        "            state=ocp.args.StandardSave(state),",
        "            state=ocp.args.StandardSave(\n"
        "                state.replace(\n"
        "                    opt_state=jax.tree.map(np.zeros_like, state.opt_state)\n"
        "                )\n"
        "            ),",
        (CJ + "test_train.py",),
        k="resume_continues_exactly",
        why="checkpoints save a zeroed optimizer state",
    ),
]


def _copy_repo(dest: pathlib.Path) -> pathlib.Path:
    repo = dest / "repo"
    ignore = shutil.ignore_patterns(
        ".git",
        ".venv*",
        "__pycache__",
        "*.egg-info",
        "checkpoints",
        ".pytest_cache",
        ".ruff_cache",
        "runs",
        "results",
        "*.gif",
    )
    shutil.copytree(ROOT, repo, ignore=ignore, symlinks=True)
    shared = ROOT.parent / "shared"
    if shared.exists():  # the real WOMD files, linked (never copied)
        (dest / "shared").symlink_to(shared)
    return repo


def _check_snippets(mutations: list[Mutation]) -> None:
    for m in mutations:
        text = (ROOT / m.file).read_text()
        count = text.count(m.old)
        if count != 1:
            raise SystemExit(
                f"mutation {m.name!r}: snippet occurs {count} times in {m.file} "
                f"(expected exactly 1); update the mutation list"
            )
        for t in m.tests:
            if not (ROOT / t).exists():
                raise SystemExit(f"mutation {m.name!r}: test file {t} is missing")


def _pytest(repo: pathlib.Path, tests, k, workers: int, timeout: float):
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
    if workers > 1:
        cmd += ["-n", str(workers)]
    if k:
        cmd += ["-k", k]
    cmd += list(tests)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(repo))
    env.pop("CI", None)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=timeout
        )
        rc, out = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as e:
        rc, out = -1, f"timeout after {timeout} s\n{e.stdout or ''}"
    return rc, out, time.perf_counter() - t0


def _summary_line(out: str) -> str:
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    failed = [ln for ln in lines if ln.startswith("FAILED") or ln.startswith("ERROR")]
    return (failed[0] if failed else (lines[-1] if lines else ""))[:160]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", help="mutation names to run")
    p.add_argument("--list", action="store_true", help="list the mutations")
    p.add_argument("--json", type=pathlib.Path, help="write the report here")
    p.add_argument("--workers", type=int, default=1, help="pytest -n per run")
    p.add_argument("--timeout", type=float, default=900.0, help="per mutation [s]")
    p.add_argument("--baseline", action="store_true", help="unmutated run first")
    args = p.parse_args(argv)
    muts = [m for m in MUTATIONS if not args.only or m.name in args.only]
    if args.only and len(muts) != len(args.only):
        known = {m.name for m in MUTATIONS}
        raise SystemExit(f"unknown mutations: {sorted(set(args.only) - known)}")
    if args.list:
        for m in muts:
            print(f"{m.name:24s} {m.file:32s} {m.why}")
        return 0
    _check_snippets(muts)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="mut_"))
    report: dict = {"root": str(ROOT), "copy": str(tmp), "mutations": []}
    try:
        repo = _copy_repo(tmp)
        probe = subprocess.run(
            [
                sys.executable,
                "-c",
                "import carplan_jax, waymax_lite;"
                "print(carplan_jax.__file__); print(waymax_lite.__file__)",
            ],
            cwd=repo,
            env=dict(os.environ, PYTHONPATH=str(repo)),
            capture_output=True,
            text=True,
            check=True,
        )
        for path in probe.stdout.split():
            if not path.startswith(str(repo)):
                raise SystemExit(f"the copy imports the working tree: {path}")
        if args.baseline:
            tests = sorted({t for m in muts for t in m.tests})
            rc, out, secs = _pytest(repo, tests, None, args.workers, args.timeout)
            report["baseline"] = {"rc": rc, "seconds": round(secs, 1)}
            print(f"baseline: rc={rc} ({secs:.0f} s) {_summary_line(out)}", flush=True)
            if rc != 0:
                print(out[-4000:])
                raise SystemExit("the unmutated tests fail; fix them first")
        for m in muts:
            target = repo / m.file
            original = target.read_text()
            target.write_text(original.replace(m.old, m.new, 1))
            try:
                rc, out, secs = _pytest(repo, m.tests, m.k, args.workers, args.timeout)
            finally:
                target.write_text(original)
            status = {0: "missed", 1: "caught"}.get(rc, "error")
            row = {
                "name": m.name,
                "file": m.file,
                "why": m.why,
                "tests": list(m.tests),
                "k": m.k,
                "status": status,
                "rc": rc,
                "seconds": round(secs, 1),
                "evidence": _summary_line(out),
            }
            report["mutations"].append(row)
            print(
                f"{status:7s} {m.name:24s} {secs:6.0f} s  {row['evidence']}", flush=True
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = report["mutations"]
    caught = sum(r["status"] == "caught" for r in rows)
    report["caught"], report["total"] = caught, len(rows)
    print()
    print("| mutation | file | status | s |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['file']} | {r['status']} | {r['seconds']} |")
    print(f"\ncaught {caught} / {len(rows)}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0 if caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
