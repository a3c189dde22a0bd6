"""Input-pipeline benchmark, JSON out.

`--mode stream` (default): the streaming input (`carplan_jax.data.stream`) on the real
WOMD records of ../shared/data/womd tiled to a large glob written by the
benchmark itself (`--shards` files of `--per-shard` records, tf.Example and
Scenario alternating):

* records/s framed + decoded (one process, per format);
* samples/s with features (`--config`'s feature config) per worker count, each
  in a fresh child process, after a warm-up (spawn and compile excluded);
* peak resident memory of the parent and of the largest worker for the first
  10 shards and for all of them, with the same number of batches;
* the feature cache (`--cache-shards` files): build time, bytes per sample and
  samples/s streamed from it.

`--mode prefetcher`: `data.Prefetcher` waiting and producer time with a producer
that sleeps `--delay` s per batch and a consumer that works `--work` s.

`--mode samples`: what one stream worker spends per sample without the feature
cache: `data.SampleBuilder` (reference lines + the jitted features and targets)
on a batch of `--batch` copies of each real WOMD scene and on a batch of
`--synthetic` distinct synthetic scenes, after a warm-up (compilation excluded);
medians over `--repeats` batches of wall time and of process CPU time per
sample, with the reference-line share. `--ref CHECKOUT` measures another
checkout of the project the same way, alternating child processes with this one
(`--rounds` each), and reports the per-scene ratio of the medians.

  python bench/bench_input.py --shards 200 --workers 1 2
  python bench/bench_input.py --mode prefetcher --batches 10 --delay 0.05 --work 0.1
  python bench/bench_input.py --mode samples --batch 32 --repeats 3 --ref ../other
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
# `--mode samples` measures the code of another checkout in a child process.
CODE_ROOT = pathlib.Path(os.environ.get("BENCH_INPUT_CODE_ROOT", ROOT)).resolve()
sys.path.insert(0, str(CODE_ROOT))

from carplan_jax import data  # noqa: E402

WOMD = ROOT.parent / "shared" / "data" / "womd"
REAL = {
    "example": WOMD / "motion_data_one_example.tfrecord",
    "scenario": WOMD / "motion_data_one_scenario.tfrecord",
}


def prefetcher(batches: int, delay: float, work: float, size: int) -> dict:
    def slow():
        for i in range(batches):
            time.sleep(delay)
            yield i

    t0 = time.perf_counter()
    with data.Prefetcher(slow(), size=size) as it:
        for _ in it:
            time.sleep(work)
    wall = time.perf_counter() - t0
    return {
        "batches": it.stats.batches,
        "producer_s": it.stats.produce_s,
        "consumer_wait_s": it.stats.wait_s,
        "wall_s": wall,
        "expected_producer_s": batches * delay,
    }


def write_glob(directory: pathlib.Path, shards: int, per_shard: int) -> str:
    from waymax_lite import io  # noqa: PLC0415

    directory.mkdir(parents=True, exist_ok=True)
    records = [next(io.read_tfrecord(REAL[k])) for k in ("example", "scenario")]
    for k in range(shards):
        path = directory / f"train.tfrecord-{k:05d}-of-{shards:05d}"
        if not path.exists():
            io.write_tfrecord(path, [records[(k + i) % 2] for i in range(per_shard)])
    return str(directory / "train.tfrecord-*")


def decode_rate(repeats: int) -> dict:
    """Records/s framed (read + CRC) and decoded to a `SimulatorState`, per format."""
    from waymax_lite import io  # noqa: PLC0415

    out = {}
    for name, path in REAL.items():
        io.load_womd_bytes(next(io.read_tfrecord(path)))  # warm
        t0 = time.perf_counter()
        for _ in range(repeats):
            raw = io.read_record_at(path, 0, 0)
        framed = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(repeats):
            io.load_womd_bytes(raw)
        decoded = time.perf_counter() - t0
        out[name] = {
            "record_mb": len(raw) / 2**20,
            "framed_records_per_s": repeats / framed,
            "decoded_records_per_s": repeats / decoded,
        }
    return out


def child(args) -> dict:
    """One stream configuration in this (fresh) process; peak memory included."""
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.data import stream  # noqa: PLC0415

    workers = args.workers[0]
    fc = _config.load_config(args.config).features
    paths = tuple(data.expand_paths(args.glob))[: args.use_shards]
    spec = stream.StreamSpec(paths, "womd", buffer=args.buffer)
    t0 = time.perf_counter()
    it = stream.stream_batches(
        spec, fc, args.batch, 0, num_workers=workers, cache_dir=None
    )
    for _ in range(workers * 2):  # spawn + compile in every worker
        next(it)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in itertools.islice(it, args.batches):
        pass
    dt = time.perf_counter() - t0
    workers_hwm = [_peak_rss_mb(p.pid) for p in multiprocessing.active_children()]
    it.close()
    samples = args.batches * args.batch
    kb = 1024  # ru_maxrss is in KiB on Linux
    return {
        "shards": len(paths),
        "workers": workers,
        "batch": args.batch,
        "samples_per_s": samples / dt,
        "samples_per_s_per_worker": samples / dt / workers,
        "warmup_s": warm,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / kb,
        "peak_rss_largest_worker_mb": max(workers_hwm, default=0.0),
    }


def _peak_rss_mb(pid: int) -> float:
    """VmHWM (peak resident set) of a live process, in MiB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return 0.0


def cached_rate(glob: str, a) -> dict:
    """The feature cache: build time, bytes per sample, samples/s read from it."""
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.data import stream  # noqa: PLC0415

    fc = _config.load_config(a.config).features
    spec = stream.StreamSpec(tuple(data.expand_paths(glob)), "womd", buffer=a.buffer)
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        store = stream.feature_cache(
            spec, fc, cache_dir=cache, num_workers=max(a.workers)
        )
        build = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in pathlib.Path(store.root).rglob("*.npy"))
        it = stream.stream_batches(spec, fc, a.batch, 0, store=store, cache_dir=cache)
        next(it)
        n = max(len(store) // a.batch, 1) * 2  # two epochs
        t0 = time.perf_counter()
        for _ in itertools.islice(it, n):
            pass
        dt = time.perf_counter() - t0
    return {
        "records": len(store),
        "build_s": build,
        "build_workers": max(a.workers),
        "bytes_per_sample": size / len(store),
        "samples_per_s_from_cache": n * a.batch / dt,
    }


def run_child(a, workers: int, use_shards: int, glob: str) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--glob",
        glob,
        "--use-shards",
        str(use_shards),
        "--workers",
        str(workers),
        "--batch",
        str(a.batch),
        "--batches",
        str(a.batches),
        "--buffer",
        str(a.buffer),
        "--config",
        a.config,
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode:
        raise RuntimeError(f"child failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _scenes(num_synthetic: int) -> dict[str, list]:
    """The two real WOMD scenes and `num_synthetic` synthetic ones (numpy)."""
    import jax  # noqa: PLC0415

    from waymax_lite import io  # noqa: PLC0415

    out = {
        name: [jax.tree.map(np.asarray, next(iter(io.load_womd(str(path)))))]
        for name, path in REAL.items()
    }
    synthetic = data.generate_states(range(num_synthetic))
    out["synthetic"] = [jax.tree.map(np.asarray, s) for s in synthetic]
    return out


def sample_cost(a) -> dict:
    """Per-sample wall / CPU time of `SampleBuilder` on each scene set (this code)."""
    import jax  # noqa: PLC0415

    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.features import reference_lines  # noqa: PLC0415

    fc = _config.load_config(a.config).features
    builder = data.SampleBuilder(fc, chunk=a.batch, fixed_chunk=True)
    out = {}
    for name, scenes in _scenes(a.synthetic).items():
        batch = [scenes[i % len(scenes)] for i in range(a.batch)]
        builder(batch)  # compile
        wall, cpu, ref = [], [], []
        for _ in range(a.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            builder(batch)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            t0 = time.perf_counter()
            for state in batch:
                reference_lines.build_reference_lines(state, fc)
            ref.append(time.perf_counter() - t0)
        per = 1e3 / a.batch
        out[name] = {
            "distinct_scenes": len(scenes),
            "ms_per_sample_wall": [t * per for t in wall],
            "ms_per_sample_cpu": [t * per for t in cpu],
            "ms_per_sample_reference_lines": [t * per for t in ref],
        }
    return {
        "code": str(pathlib.Path(data.__file__).resolve().parents[1]),
        "commit": _git_head(pathlib.Path(data.__file__).resolve().parents[1]),
        "jax": jax.__version__,
        "scenes": out,
    }


def _git_head(root: pathlib.Path) -> str | None:
    out = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
    )
    dirty = subprocess.run(
        ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode:
        return None
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _run_sample_child(a, code_root: pathlib.Path) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--mode",
        "samples",
        "--child",
        "--batch",
        str(a.batch),
        "--repeats",
        str(a.repeats),
        "--synthetic",
        str(a.synthetic),
        "--config",
        a.config,
    ]
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "BENCH_INPUT_CODE_ROOT": str(code_root),
        "PYTHONPATH": str(code_root),
    }
    out = subprocess.run(
        cmd, capture_output=True, text=True, env=env, cwd=code_root, check=False
    )
    if out.returncode:
        raise RuntimeError(f"child failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def samples(a) -> dict:
    """`--mode samples`: this code (and `--ref`), child processes alternating."""
    import statistics  # noqa: PLC0415

    import jax  # noqa: PLC0415

    from carplan_jax.training import provenance  # noqa: PLC0415

    trees = {"this": ROOT}
    if a.ref:
        trees["ref"] = pathlib.Path(a.ref).resolve()
    load = [os.getloadavg()]
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(a.rounds):
        for key, root in trees.items():
            runs[key].append(_run_sample_child(a, root))
            load.append(os.getloadavg())

    def medians(key: str) -> dict:
        scenes = runs[key][0]["scenes"]
        return {
            name: {
                field.replace("ms_per_sample_", "median_ms_per_sample_"): (
                    statistics.median(
                        v for r in runs[key] for v in r["scenes"][name][field]
                    )
                )
                for field in scenes[name]
                if field.startswith("ms_per_sample")
            }
            | {"distinct_scenes": scenes[name]["distinct_scenes"]}
            for name in scenes
        }

    out = {
        "machine": {
            "cpu": provenance.cpu_model(),
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "jax": jax.__version__,
            "numpy": np.__version__,
            "load_average_1_5_15": load,
        },
        "feature_config": a.config,
        "batch": a.batch,
        "repeats_per_round": a.repeats,
        "rounds": a.rounds,
        "budget_ms_per_sample": 250.0 / 32,
    }
    for key in trees:
        out[key] = {
            "code": runs[key][0]["code"],
            "commit": runs[key][0]["commit"],
            "scenes": medians(key),
        }
    if a.ref:
        out["speedup_ref_over_this"] = {
            name: {
                kind: out["ref"]["scenes"][name][f"median_ms_per_sample_{kind}"]
                / out["this"]["scenes"][name][f"median_ms_per_sample_{kind}"]
                for kind in ("wall", "cpu", "reference_lines")
            }
            for name in out["this"]["scenes"]
        }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--mode", choices=["stream", "prefetcher", "samples"], default="stream"
    )
    p.add_argument("--shards", type=int, default=200)
    p.add_argument("--per-shard", type=int, default=2)
    p.add_argument("--dir", default=None, help="where the glob is written (temp)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--buffer", type=int, default=1024)
    p.add_argument("--config", default="cpu")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--cache-shards", type=int, default=20, help="feature-cache glob")
    p.add_argument(
        "--train-samples-per-s",
        type=float,
        default=29.07,
        help=(
            "the `cpu` config's training rate to compare with (29.07: the shipped "
            "checkpoint's run on the 2-core CPU machine)"
        ),
    )
    # samples mode
    p.add_argument("--ref", default=None, help="another checkout to compare with")
    p.add_argument("--rounds", type=int, default=2, help="child processes per tree")
    p.add_argument("--synthetic", type=int, default=32, help="synthetic scenes")
    # prefetcher mode
    p.add_argument("--delay", type=float, default=0.05)
    p.add_argument("--work", type=float, default=0.1)
    p.add_argument("--size", type=int, default=2)
    # child
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--glob", default="", help=argparse.SUPPRESS)
    p.add_argument("--use-shards", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(sample_cost(a) if a.mode == "samples" else child(a)))
        return 0
    if a.mode == "samples":
        if not all(path.exists() for path in REAL.values()):
            print(f"the real WOMD files are needed: {WOMD}", file=sys.stderr)
            return 1
        print(json.dumps(samples(a), indent=2))
        return 0
    if a.mode == "prefetcher":
        out = {
            "fast_consumer": prefetcher(a.batches, a.delay, 0.0, a.size),
            "slow_consumer": prefetcher(a.batches, a.delay, a.work, a.size),
        }
        print(json.dumps(out, indent=2))
        return 0
    if not all(path.exists() for path in REAL.values()):
        print(f"the real WOMD files are needed: {WOMD}", file=sys.stderr)
        return 1
    import jax  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        directory = pathlib.Path(a.dir or tmp)
        directory.mkdir(parents=True, exist_ok=True)
        glob = write_glob(directory, a.shards, a.per_shard)
        runs = [run_child(a, w, a.shards, glob) for w in a.workers]
        cache_glob = write_glob(directory / "cache_src", a.cache_shards, a.per_shard)
        small = run_child(a, 1, min(10, a.shards), glob)
        large = next(r for r in runs if r["workers"] == 1) if 1 in a.workers else None
        out = {
            "machine": f"{os.cpu_count()} CPUs, jax {jax.__version__}",
            "glob": f"{a.shards} TFRecord files x {a.per_shard} real WOMD records",
            "feature_config": a.config,
            "decode": decode_rate(a.repeats),
            "stream": runs,
            "memory_10_vs_all_shards_mb": {
                "10": small["peak_rss_mb"],
                str(a.shards): large["peak_rss_mb"] if large else None,
            },
            "feature_cache": cached_rate(cache_glob, a),
            "per_worker_vs_training_rate": {
                str(r["workers"]): r["samples_per_s_per_worker"] / a.train_samples_per_s
                for r in runs
            },
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
