"""Training throughput: FLOPs, achieved GFLOP/s against the machine's matmul rate,
and where a training-loop step's time goes; optionally against another revision.

For each preset, on one fixed batch of synthetic store samples:

- `grad_gflop`: FLOPs of the loss value + gradient (XLA cost analysis of the
  compiled program; the state perturbation included), `grad_s` its median time,
  `grad_gflops` = the two's ratio, and `grad_share_of_matmul` = that rate over
  `matmul_gflops`, the rate of a 1024 x 1024 float32 matmul measured in the same
  process;
- `step_s`: the jitted train step (gradient + clip + AdamW, state donated),
  so `update_s = step_s - grad_s` is the optimizer's share;
- the real loop (`carplan_jax.training.train`, `--steps` steps after the first):
  `loop_step_s`, `loop_samples_per_s`, the host input wait per step
  (`input_wait_s`), and `loop_overhead_s = loop_step_s - step_s - input_wait_s`
  (dispatch, host transfer, metric fetch, logging);
- `validation_s_per_step`: one open-loop validation plus one closed-loop dev
  validation timed on `--dev-scenes` scenes and scaled to the preset's
  `closed_loop_scenes`, amortised over its `closed_loop_every` steps.

`--ref REV` runs this same measurement on a `git worktree` of REV (checked out
in a temporary directory, its own code imported) in the same invocation, the
two alternating `--rounds` times, and prints the ratios (this / REV):

    python bench/bench_train.py --configs cpu --ref REV

Prints one JSON object with the machine, versions and load average.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _median_time(fn, repeats: int) -> float:
    import jax  # noqa: PLC0415

    jax.block_until_ready(fn())  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_gflops(n: int = 1024, repeats: int = 20) -> float:
    """float32 `n x n` matmul rate of this process [GFLOP/s]."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    mm = jax.jit(jnp.matmul)
    return 2 * n**3 / _median_time(lambda: mm(a, b), repeats) / 1e9


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def measure(name: str, steps: int, repeats: int, overrides: list[str], dev: int):
    """One preset's record (imports the project found on `sys.path`)."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    # Compiled programs are shared with the loop below through this cache.
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxc_"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.training import loop as train  # noqa: PLC0415
    from carplan_jax.training import (
        optim,  # noqa: PLC0415
        parallel,  # noqa: PLC0415
    )
    from carplan_jax.training import state as train_state  # noqa: PLC0415
    from carplan_jax.training import task as task_lib  # noqa: PLC0415
    from carplan_jax.training.step import jit_train_step, make_train_step  # noqa: PLC0415

    base = _config.load_config(name, overrides)
    b = base.train.batch_size
    pool_b = max(b, 2 * jax.device_count())
    cache = tempfile.mkdtemp(prefix="bench_train_cache_")
    cfg = _config.load_config(
        name,
        [
            # A small in-memory pool, not the run's sample store.
            f"train.synthetic_pool={pool_b}",
            "train.train_samples=0",
            "train.closed_loop_every=0",
            "train.eval_every=0",
            "train.ckpt_every=0",
            "train.eval_size=0",
            "train.export_policy=false",
            f"train.cache_dir={cache}",
            f"train.num_steps={steps + 1}",
            *overrides,
        ],
    )
    rec: dict = {"config": name, "batch_size": b}
    t0 = time.perf_counter()
    task = task_lib.make_task(cfg)
    batch = jax.tree.map(jnp.asarray, next(task.train_batches(0)))
    rec["pool_build_s"] = round(time.perf_counter() - t0, 2)
    params = task.init_params(jax.random.key(0))
    key = jax.random.key(1)

    t0 = time.perf_counter()
    grad = jax.jit(jax.value_and_grad(task.loss_fn, has_aux=True))
    grad_c = grad.lower(params, batch, key).compile()
    rec["grad_compile_s"] = round(time.perf_counter() - t0, 1)
    flops = _flops(grad_c)

    # The step as the loop builds it (same mesh and shardings), so that the
    # persistent compilation cache hands the loop this compiled program.
    tx, schedule = optim.make_optimizer(cfg.optim, cfg.train.num_steps)
    mesh = parallel.make_mesh()
    step_c = jit_train_step(make_train_step(task.loss_fn, tx, schedule), mesh)
    # A copy: the step donates its state, `params` stays for the gradient calls.
    state = train_state.create(jax.tree.map(jnp.copy, params), tx, jax.random.key(2))
    holder = {"state": jax.device_put(state, parallel.replicated(mesh))}
    sharded = parallel.shard_batch(jax.tree.map(np.asarray, batch), mesh)

    def run_step():
        holder["state"], m = step_c(holder["state"], sharded)
        return m

    # Interleaved, so that a change of the host's speed hits all three alike.
    times = {"grad": [], "step": [], "matmul": []}
    mm_a = jax.random.normal(jax.random.key(0), (1024, 1024), jnp.float32)
    mm = jax.jit(jnp.matmul)
    fns = {
        "grad": lambda: grad_c(params, batch, key),
        "step": run_step,
        "matmul": lambda: mm(mm_a, mm_a),
    }
    for fn in fns.values():
        jax.block_until_ready(fn())

    def timed_calls(n_rounds: int) -> None:
        for _ in range(n_rounds):
            for k, fn in fns.items():
                n = 10 if k == "matmul" else 1
                t0 = time.perf_counter()
                for _ in range(n):
                    out = fn()
                jax.block_until_ready(out)
                times[k].append((time.perf_counter() - t0) / n)

    # Half the isolated calls before the loop and half after it, so that the
    # loop's figures and the isolated ones see the same host on average.
    timed_calls((repeats + 1) // 2)
    with tempfile.TemporaryDirectory() as workdir:
        summary = train.train(cfg, workdir, task=task, progress=False)
    timed_calls(repeats // 2)
    med = {k: statistics.median(v) for k, v in times.items()}
    mm_rate = 2 * 1024**3 / med["matmul"] / 1e9
    loop = summary["step_time_s"]
    wait = summary["input_share"] * loop
    rec.update(
        grad_gflop=round(flops / 1e9, 2),
        grad_s=round(med["grad"], 4),
        grad_gflops=round(flops / med["grad"] / 1e9, 1),
        matmul_gflops=round(mm_rate, 1),
        grad_share_of_matmul=round(flops / med["grad"] / 1e9 / mm_rate, 3),
        step_s=round(med["step"], 4),
        update_s=round(med["step"] - med["grad"], 4),
        params=int(sum(x.size for x in jax.tree.leaves(params["policy"]))),
        loop_steps=steps,
        loop_step_s=round(loop, 4),
        loop_samples_per_s=round(summary["samples_per_s"], 2),
        loop_wall_s=round(summary["wall_s"], 1),
        input_wait_s=round(wait, 4),
        loop_overhead_s=round(loop - med["step"] - wait, 4),
    )
    holder.clear()
    if dev > 0:
        rec.update(_validation(name, overrides, cache, dev, params))
        if rec.get("validation_s_per_step") is not None:
            rec["loop_with_validation_samples_per_s"] = round(
                b / (loop + rec["validation_s_per_step"]), 2
            )
    return rec


def _validation(name, overrides, cache, dev, params) -> dict:
    """Open- and closed-loop validation cost per training step of the preset."""
    import jax  # noqa: PLC0415

    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import evaluation  # noqa: PLC0415

    full = _config.load_config(name, overrides)
    tc = full.train
    if not tc.closed_loop_every or not tc.closed_loop_scenes:
        return {}
    cfg = dataclasses.replace(full, train=dataclasses.replace(tc, cache_dir=cache))
    validator = evaluation.make_closed_loop_validator(
        cfg,
        dev,
        batch_size=tc.closed_loop_batch_size,
        agents=tc.closed_loop_agents,
        cache_dir=cache,
    )
    policy = jax.device_get(params["policy"])
    t0 = time.perf_counter()
    validator(policy)  # compiles
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    validator(policy)
    per_scene = (time.perf_counter() - t0) / dev
    closed = per_scene * tc.closed_loop_scenes
    return {
        "dev_scenes_timed": dev,
        "closed_loop_validation_s": round(closed, 1),
        "closed_loop_first_call_s": round(first, 1),
        "validation_s_per_step": round(closed / tc.closed_loop_every, 4),
    }


def _machine() -> dict:
    import jax  # noqa: PLC0415

    sys.path.insert(0, str(ROOT))
    from carplan_jax.training.provenance import cpu_model  # noqa: PLC0415

    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": __import__("jaxlib").__version__,
        "load_average": os.getloadavg(),
    }


def _revision(root: pathlib.Path) -> str:
    out = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
    )
    return out.stdout.strip() or "unknown"


@contextlib.contextmanager
def _worktree(rev: str):
    with tempfile.TemporaryDirectory(prefix="bench_ref_") as parent:
        path = pathlib.Path(parent) / "tree"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev],
            check=True,
            capture_output=True,
        )
        try:
            yield path
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
                capture_output=True,
            )


def _run_in(root: pathlib.Path, args, name: str) -> dict:
    """This script's measurement in a child process importing `root`'s code."""
    env = dict(os.environ, PYTHONPATH=str(root))
    cmd = [
        sys.executable,
        str(pathlib.Path(__file__).resolve()),
        "--child",
        "--configs",
        name,
        "--steps",
        str(args.steps),
        "--repeats",
        str(args.repeats),
        "--dev-scenes",
        str(args.dev_scenes),
    ]
    for o in args.overrides:
        cmd += ["--set", o]
    out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"measurement in {root} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


_RATIO_KEYS = (
    "loop_samples_per_s",
    "loop_with_validation_samples_per_s",
    "grad_gflops",
)
_INVERSE_KEYS = ("grad_s", "step_s", "loop_step_s", "grad_gflop")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", default="cpu", help="comma-separated presets")
    p.add_argument("--steps", type=int, default=20, help="timed loop steps")
    p.add_argument("--repeats", type=int, default=7, help="timed program calls")
    p.add_argument("--dev-scenes", type=int, default=16, help="0: no validation")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--ref", default="", help="also measure this git revision")
    p.add_argument("--rounds", type=int, default=1, help="alternations with --ref")
    p.add_argument("--out", default="", help="also write the JSON here")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    names = [n.strip() for n in args.configs.split(",") if n.strip()]
    if args.child:
        rec = measure(
            names[0], args.steps, args.repeats, args.overrides, args.dev_scenes
        )
        print(json.dumps(rec))
        return 0
    result = {"machine": _machine(), "revision": _revision(ROOT), "configs": {}}
    if not args.ref:
        sys.path.insert(0, str(ROOT))
        for name in names:
            result["configs"][name] = measure(
                name, args.steps, args.repeats, args.overrides, args.dev_scenes
            )
            print(json.dumps(result["configs"][name]), file=sys.stderr)
    else:
        result["ref"] = args.ref
        with _worktree(args.ref) as ref_root:
            result["ref_revision"] = _revision(ref_root)
            for name in names:
                runs = {"this": [], "ref": []}
                for _ in range(args.rounds):
                    for tag, root in (("ref", ref_root), ("this", ROOT)):
                        runs[tag].append(_run_in(root, args, name))
                        print(tag, json.dumps(runs[tag][-1]), file=sys.stderr)
                entry = {"this": runs["this"], "ref": runs["ref"], "ratio": {}}
                for k in _RATIO_KEYS + _INVERSE_KEYS:
                    a = [r.get(k) for r in runs["this"]]
                    r_ = [r.get(k) for r in runs["ref"]]
                    if None in a or None in r_:
                        continue
                    ma, mr = statistics.median(a), statistics.median(r_)
                    ratio = ma / mr if k in _RATIO_KEYS else mr / ma
                    entry["ratio"][k] = round(ratio, 3)
                result["configs"][name] = entry
    result["machine"]["load_average_end"] = os.getloadavg()
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
