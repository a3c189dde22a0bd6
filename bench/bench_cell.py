"""Projected wall time of one ablation cell of the shipped recipe on this machine.

A cell (`carplan ablate`) is: the synthetic sample store, `--steps` training
steps, a closed-loop dev validation every `--dev-every` steps on `--dev-scenes`
scenes, and two closed-loop evaluations (reactive, non-reactive) of the selected
policy on `--val-scenes` scenes. Each part is timed here on a small sample of
its work and scaled:

- store: `--store-scenes` episodes simulated and turned into samples as a store
  writer does (after a warm-up), per core, shared by 2 writers, scaled to
  `--store-samples` samples (the writers' start-up not included);
- training: the real loop (`bench_train.measure`: compile, then steady steps);
- dev validation: the training's closed-loop validator on `--time-scenes` dev
  scenes (after its compile), scaled to `--dev-scenes`;
- evaluation: `evaluation.evaluate_carplan` per agent mode, its per-scene
  cost the difference of a call over 3 x `--time-scenes` dev scenes and one
  over `--time-scenes` (every call compiles its rollout: the compile cancels,
  and is counted once), scaled to `--val-scenes`.

    python bench/bench_cell.py --config cpu [--ref REV]

Prints one JSON object (machine, versions, load average; with `--ref`, the same
projection for that revision, measured in the same invocation, and the ratio).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench_train  # noqa: E402


def _store_seconds_per_sample(cfg, scenes: int, workers: int) -> dict:
    """Steady-state store cost per sample on `workers` cores: episodes simulated
    in lockstep and their samples built, as a store writer process does, after
    one warm-up episode (a writer compiles the features program once)."""
    from carplan_jax import data  # noqa: PLC0415
    from waymax_lite import synthetic  # noqa: PLC0415

    builder = data.SampleBuilder(cfg.features, fixed_chunk=True)
    syn = synthetic.SyntheticConfig()
    first = data.HOLDOUT_SIZE + 5_000_000

    def episodes(lo: int, hi: int) -> int:
        flats = []
        for res in synthetic.generate_windows_batch(
            data.TRAIN_SPLIT, range(lo, hi), syn, 8, 10
        ):
            flats.extend(f for f, _ in res)
        builder([synthetic.state_from_flat(f) for f in flats])
        return len(flats)

    episodes(first, first + 1)
    t0 = time.perf_counter()
    n = episodes(first + 1, first + 1 + scenes)
    seconds = time.perf_counter() - t0
    return {
        "store_samples_timed": n,
        "store_s_per_sample": seconds / max(n, 1) / workers,
    }


def _eval_seconds_per_scene(cfg, params, scenes: int, agents: str) -> dict:
    """Steady-state closed-loop evaluation cost per scene, by difference.

    Every `evaluate_carplan` call builds and compiles its rollout program, so
    a second call is no warm-up: the per-scene cost is the difference of a
    call over `3 * scenes` scenes and one over `scenes` (each compiles once),
    divided by the `2 * scenes` extra scenes.
    """
    import jax  # noqa: PLC0415

    from carplan_jax import evaluation  # noqa: PLC0415
    from waymax_lite import cli as wl_cli  # noqa: PLC0415

    states = list(wl_cli.iter_scenarios("synthetic-dev", 3 * scenes))
    policy = jax.device_get(params["policy"])

    def call(part):
        kw = dict(agents=agents, progress=False, total=len(part), batch_size=scenes)
        t0 = time.perf_counter()
        evaluation.evaluate_carplan(policy, cfg, part, **kw)
        return time.perf_counter() - t0

    first = call(states[:scenes])
    three = call(states)
    per_scene = max(three - first, 0.0) / (2 * scenes)
    return {
        f"eval_{agents}_s_per_scene": per_scene,
        f"eval_{agents}_first_s": max(first - per_scene * scenes, 0.0),
    }


def measure(args) -> dict:
    import jax  # noqa: PLC0415

    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import policy  # noqa: PLC0415

    cfg = _config.load_config(args.config, args.overrides)
    rec = bench_train.measure(
        args.config, args.loop_steps, 3, args.overrides, args.time_scenes
    )
    rec.update(_store_seconds_per_sample(cfg, args.store_scenes, 2))
    # Untrained policy params: the rollout costs the same (no task, so no store).
    params = {"policy": policy.init(jax.random.key(0), cfg)}
    for agents in ("idm", "log"):
        rec.update(_eval_seconds_per_scene(cfg, params, args.time_scenes, agents))
    per_val = rec["closed_loop_validation_s"] / cfg.train.closed_loop_scenes
    parts = {
        "store_s": rec["store_s_per_sample"] * args.store_samples,
        "train_compile_s": rec["loop_wall_s"] - rec["loop_step_s"] * args.loop_steps,
        "train_steps_s": rec["loop_step_s"] * args.steps,
        "dev_validations_s": (args.steps // args.dev_every) * per_val * args.dev_scenes,
        "evaluations_s": sum(
            rec[f"eval_{a}_s_per_scene"] * args.val_scenes + rec[f"eval_{a}_first_s"]
            for a in ("idm", "log")
        ),
    }
    parts = {k: round(v, 1) for k, v in parts.items()}
    return {
        "config": args.config,
        "parts_s": parts,
        "cell_min": round(sum(parts.values()) / 60, 1),
        "measured": rec,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--steps", type=int, default=8000)
    p.add_argument("--store-samples", type=int, default=55_000)
    p.add_argument("--dev-every", type=int, default=1000)
    p.add_argument("--dev-scenes", type=int, default=256)
    p.add_argument("--val-scenes", type=int, default=1000)
    p.add_argument("--time-scenes", type=int, default=16)
    p.add_argument("--store-scenes", type=int, default=16)
    p.add_argument("--loop-steps", type=int, default=30)
    p.add_argument("--ref", default="")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args)))
        return 0
    out = {
        "machine": bench_train._machine(),
        "revision": bench_train._revision(bench_train.ROOT),
    }
    flags = list(argv if argv is not None else sys.argv[1:])
    if args.ref:
        i = flags.index("--ref")
        flags = flags[:i] + flags[i + 2 :]
    if not args.ref:
        sys.path.insert(0, str(bench_train.ROOT))
        out["this"] = measure(args)
    else:
        with bench_train._worktree(args.ref) as ref_root:
            out["ref"] = args.ref
            for tag, root in (("ref_cell", ref_root), ("this", bench_train.ROOT)):
                out[tag] = _child(root, flags)
                print(tag, json.dumps(out[tag]), file=sys.stderr)
        out["ratio_cell_time"] = round(
            out["ref_cell"]["cell_min"] / out["this"]["cell_min"], 2
        )
    out["machine"]["load_average_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))
    return 0


def _child(root: pathlib.Path, flags: list[str]) -> dict:
    import subprocess  # noqa: PLC0415

    env = dict(os.environ, PYTHONPATH=str(root))
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--child", *flags]
    res = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(f"cell measurement in {root} failed:\n{res.stderr[-4000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    sys.exit(main())
