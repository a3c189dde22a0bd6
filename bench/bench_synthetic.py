"""Synthetic scenario generation throughput (prints JSON).

By default measures the training set's generator path: CPU ms per sample of
`generate_windows` (8 windows of 91 steps per simulated episode, stride 10, as
the sample store writes them; feature building excluded) on fixed
`synthetic-train` episodes, single-threaded, in a fresh child process per
round; and, where the checkout has it, of `generate_windows_batch` (episodes
stepped together). With `--ref DIR` the same child measurement runs on that
checkout too (its own PYTHONPATH and working directory), the two interleaved
round by round, and the JSON has the same-run ratios of the medians. The
projected store times assume `--cores` processes that are CPU-bound.

`--full` adds the older in-process measurements of this checkout: scenarios/s
single-threaded, one batch of `--batch` (serial; with a fresh `--workers`
pool), the persistent pool of `iterate_batches`, `generate_windows` with
feature building, and the sample-store writer end to end. Wall times depend
on the load of the machine, which is printed (before and after).

Usage: python bench/bench_synthetic.py [--ref /path/to/checkout] [--rounds 3]
         [--episodes 6] [--batch-episodes N] [--windows 8] [--stride 10]
         [--cores 2] [--full ...]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
STORE_TARGETS = (55_000, 200_000)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", default=None, help="reference checkout to compare")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=6, help="episodes per round")
    ap.add_argument(
        "--batch-episodes", type=int, default=None, help="default: --episodes"
    )
    ap.add_argument("--first-episode", type=int, default=5000)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--num", type=int, default=40)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--split", default="synthetic-train")
    ap.add_argument("--windows", type=int, default=8)
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--store-scenes", type=int, default=16, help="0: skip the store")
    ap.add_argument("--config", default="cpu", help="feature config of the store")
    ap.add_argument("--target", type=int, default=200_000)
    args = ap.parse_args()
    if args.batch_episodes is None:
        args.batch_episodes = args.episodes
    if args.child:
        print(json.dumps(_child(args)))
        return
    load_before = os.getloadavg()
    trees = {"this": ROOT}
    if args.ref:
        trees["ref"] = pathlib.Path(args.ref).resolve()
    rounds = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            rounds[name].append(_run_child(tree, args))
    gen = {name: _summary(rs, args) for name, rs in rounds.items()}
    out = dict(
        bench="synthetic_generation",
        generator=dict(
            split=args.split,
            episodes_per_round=args.episodes,
            first_episode=args.first_episode,
            windows=args.windows,
            stride=args.stride,
            rounds=args.rounds,
            trees={name: _tree_info(tree) for name, tree in trees.items()},
            **gen,
        ),
    )
    if args.ref:
        ref = gen["ref"]["single_ms_per_sample"]
        out["generator"]["ratio_ref_over_this"] = {
            k: round(ref / gen["this"][k], 2)
            for k in ("single_ms_per_sample", "batched_ms_per_sample")
            if gen["this"].get(k)
        }
    if args.full:
        out["full"] = _full(args)
    out.update(_machine(load_before))
    print(json.dumps(out, indent=2))


def _run_child(tree: pathlib.Path, args) -> dict:
    """One round of `_child` in a fresh process on checkout `tree`."""
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_PLATFORMS="cpu")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"  # per core
    cmd = [sys.executable, str(ROOT / "bench" / "bench_synthetic.py")]
    cmd += ["--child", "gen", "--split", args.split, "--episodes", str(args.episodes)]
    cmd += ["--batch-episodes", str(args.batch_episodes)]
    cmd += ["--first-episode", str(args.first_episode)]
    cmd += ["--windows", str(args.windows), "--stride", str(args.stride)]
    res = subprocess.run(
        cmd, cwd=tree, env=env, capture_output=True, text=True, check=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def _child(args) -> dict:
    """CPU ms per generated sample on this process's `waymax_lite` (one round)."""
    from waymax_lite import synthetic as S  # noqa: PLC0415

    cfg = S.SyntheticConfig()
    # First-call costs (imports, caches) are paid before timing.
    S.generate_windows(args.split, 10**6, cfg, args.windows, args.stride)
    first = args.first_episode
    single = range(first, first + args.episodes)
    c0, samples = time.process_time(), 0
    for i in single:
        try:
            samples += len(
                S.generate_windows(args.split, i, cfg, args.windows, args.stride)
            )
        except S.GenerationError:
            pass
    out = dict(single_ms_per_sample=1000 * (time.process_time() - c0) / max(samples, 1))
    out["single_samples"] = samples
    if hasattr(S, "generate_windows_batch"):
        batch = range(first, first + args.batch_episodes)
        c0 = time.process_time()
        res = S.generate_windows_batch(
            args.split, batch, cfg, args.windows, args.stride
        )
        n = sum(len(r) for r in res)
        out["batched_ms_per_sample"] = 1000 * (time.process_time() - c0) / max(n, 1)
        out["batched_samples"] = n
    return out


def _summary(rounds: list, args) -> dict:
    """Medians over rounds and the projected store times on `args.cores` cores."""
    out = {}
    for key in ("single_ms_per_sample", "batched_ms_per_sample"):
        vals = [r[key] for r in rounds if key in r]
        if not vals:
            continue
        med = statistics.median(vals)
        out[key] = round(med, 2)
        out[key.replace("_ms_per_sample", "_rounds_ms")] = [round(v, 2) for v in vals]
        out[key.replace("ms_per_sample", "store_minutes")] = {
            str(n): round(n * med / 1000 / args.cores / 60, 1) for n in STORE_TARGETS
        }
    out["samples_per_round"] = rounds[0].get("single_samples")
    return out


def _tree_info(tree: pathlib.Path) -> dict:
    def git(*a):
        r = subprocess.run(["git", "-C", str(tree), *a], capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None

    status = git("status", "--porcelain", "--untracked-files=no")
    return dict(
        path=str(tree),
        commit=git("rev-parse", "--short", "HEAD"),
        dirty=None if status is None else bool(status),
    )


def _machine(load_before) -> dict:
    import numpy  # noqa: PLC0415
    import scipy  # noqa: PLC0415

    try:
        from carplan_jax.training import provenance  # noqa: PLC0415

        cpu = provenance.cpu_model()
    except ImportError:
        cpu = platform.processor() or None
    return dict(
        cpus=os.cpu_count(),
        cpu_model=cpu,
        machine=platform.machine(),
        python=platform.python_version(),
        numpy=numpy.__version__,
        scipy=scipy.__version__,
        load_avg_before=[round(x, 2) for x in load_before],
        load_avg_after=[round(x, 2) for x in os.getloadavg()],
    )


def _full(args) -> dict:
    """The in-process measurements of this checkout (`--full`)."""
    from waymax_lite import synthetic as S  # noqa: PLC0415

    cfg = S.SyntheticConfig()
    S.generate_scenario(args.split, 10**6, cfg)  # warm imports / first-call costs
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(args.num):
        S.generate_scenario(args.split, k, cfg)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    t1 = time.perf_counter()
    S.generate_batch(args.split, range(1000, 1000 + args.batch), cfg)
    batch_serial = time.perf_counter() - t1
    batch_pool = stream_pool = None
    if args.workers > 0:
        t2 = time.perf_counter()
        S.generate_batch(
            args.split, range(2000, 2000 + args.batch), cfg, num_workers=args.workers
        )
        batch_pool = time.perf_counter() - t2
        # persistent pool (training stream): steady-state time per batch
        it = S.iterate_batches(
            args.split,
            args.batch,
            start=3000,
            config=cfg,
            num_workers=args.workers,
            num_batches=3,
        )
        next(it)
        t3 = time.perf_counter()
        for _ in it:
            pass
        stream_pool = (time.perf_counter() - t3) / 2
    windows = _windows(args, cfg)
    store = _store(args) if args.store_scenes > 0 else None
    return dict(
        config=dict(
            max_num_objects=cfg.max_num_objects,
            max_num_rg_points=cfg.max_num_rg_points,
            num_paths=cfg.num_paths,
            points_per_path=cfg.points_per_path,
        ),
        scenes=args.num,
        scenarios_per_s_single_thread=round(args.num / wall, 2),
        cpu_ms_per_scene=round(1000 * cpu / args.num, 1),
        batch=args.batch,
        batch_serial_s=round(batch_serial, 2),
        batch_pool_s=None if batch_pool is None else round(batch_pool, 2),
        stream_pool_s_per_batch=None if stream_pool is None else round(stream_pool, 2),
        pool_workers=args.workers,
        windows=windows,
        store=store,
    )


def _windows(args, cfg) -> dict:
    """Samples/s of several windows per episode (single process)."""
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import data  # noqa: PLC0415
    from waymax_lite import synthetic as S  # noqa: PLC0415

    n = max(args.num // 4, 2)
    t0, c0, flats = time.perf_counter(), time.process_time(), []
    for k in range(n):
        try:
            res = S.generate_windows(
                args.split, 5000 + k, cfg, args.windows, args.stride
            )
            flats += [f for f, _ in res]
        except S.GenerationError:
            pass
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    samples = len(flats)
    # Steady-state feature cost (compiled once before timing).
    states = [S.state_from_flat(f) for f in flats]
    builder = data.SampleBuilder(
        _config.load_config(args.config).features, fixed_chunk=True
    )
    builder(states[:1])
    c1 = time.process_time()
    builder(states)
    feat = (time.process_time() - c1) / max(samples, 1)
    per = cpu / max(samples, 1) + feat
    return dict(
        feature_cpu_ms_per_sample=round(1000 * feat, 1),
        projected_hours_for_target_steady=round(
            args.target * per / max(args.workers, 1) / 3600, 2
        ),
        windows_per_episode=args.windows,
        cpu_ms_per_sample=round(1000 * cpu / max(samples, 1), 1),
        stride_steps=args.stride,
        episodes=n,
        accepted_windows_per_episode=round(samples / n, 2),
        samples_per_s_single_thread=round(samples / wall, 2),
    )


def _store(args) -> dict:
    """The sample-store writer end to end (fresh temporary store)."""
    import tempfile  # noqa: PLC0415

    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import data  # noqa: PLC0415

    fc = _config.load_config(args.config).features
    # As many samples as `store_scenes` episodes give, one shard per worker-job.
    per_shard = max(args.store_scenes // max(args.workers, 1), 1)
    target = args.store_scenes * args.windows * 8 // 10
    import resource  # noqa: PLC0415

    def cpu_s():
        own = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    with tempfile.TemporaryDirectory() as root:
        t0, c0 = time.perf_counter(), cpu_s()
        store = data.write_sample_store(
            root,
            target,
            fc,
            windows=args.windows,
            stride=args.stride,
            scenes_per_shard=per_shard,
            num_workers=args.workers,
            progress=False,
        )
        wall = time.perf_counter() - t0
        cpu = cpu_s() - c0
        written = sum(store.counts)
        nbytes = sum(
            f.stat().st_size for f in __import__("pathlib").Path(store.root).rglob("*")
        )
    rate = written / wall
    return dict(
        feature_config=args.config,
        workers=args.workers,
        samples_written=written,
        wall_s=round(wall, 1),
        samples_per_s=round(rate, 2),
        # CPU seconds per sample (all processes; start-up and compilation
        # included): on an otherwise idle machine the writer is CPU-bound, so
        # the target takes about target * cpu_s_per_sample / workers.
        cpu_s_per_sample=round(cpu / max(written, 1), 3),
        projected_hours_cpu_bound=round(
            args.target * cpu / max(written, 1) / max(args.workers, 1) / 3600, 2
        ),
        bytes_per_sample=round(nbytes / max(written, 1)),
        target_samples=args.target,
        projected_hours_for_target=round(args.target / rate / 3600, 2),
        projected_disk_gb_for_target=round(args.target * nbytes / written / 1e9, 1),
    )


if __name__ == "__main__":
    main()
