"""Synthetic scenario generation throughput (prints JSON).

Measures, at the default `SyntheticConfig` sizes: scenarios/s generated
single-threaded (host numpy, including the SimulatorState conversion), the
CPU time per scene, the time of one batch of 32 (serial; with a fresh 2-process
pool, start-up included) and the steady-state time per batch of the persistent
pool of `iterate_batches` (the training stream). Wall times depend on the load
of the machine, which is printed.

Usage: python bench/bench_synthetic.py [--num 40] [--batch 32] [--workers 2]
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
                cpus=os.cpu_count(),
                load_avg_1m=round(os.getloadavg()[0], 2),
                machine=platform.machine(),
            ),
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
