"""Synthetic scenario generation throughput (prints JSON).

Measures, at the default `SyntheticConfig` sizes: scenarios/s generated
single-threaded (host numpy, including the SimulatorState conversion), the
CPU time per scene, the time of one batch of 32 (serial; with a fresh 2-process
pool, start-up included) and the steady-state time per batch of the persistent
pool of `iterate_batches` (the training stream). Then the training set's
path: samples/s of `generate_windows` (several 91-step windows per simulated
episode) and of the sample-store writer (`carplan_jax.data.write_sample_store`:
windows + features + shards on disk, `--workers` processes, start-up included),
with the projected time to write `--target` samples. Wall times depend on the
load of the machine, which is printed.

Usage: python bench/bench_synthetic.py [--num 40] [--batch 32] [--workers 2]
         [--windows 8] [--stride 10] [--store-scenes 16] [--config cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

from waymax_lite import synthetic as S


def main():
    ap = argparse.ArgumentParser()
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
    print(
        json.dumps(
            dict(
                bench="synthetic_generation",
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
                stream_pool_s_per_batch=None
                if stream_pool is None
                else round(stream_pool, 2),
                pool_workers=args.workers,
                windows=windows,
                store=store,
                cpus=os.cpu_count(),
                load_avg_1m=round(os.getloadavg()[0], 2),
                machine=platform.machine(),
            ),
            indent=2,
        )
    )


def _windows(args, cfg) -> dict:
    """Samples/s of several windows per episode (single process)."""
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import data  # noqa: PLC0415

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
