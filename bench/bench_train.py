"""Training throughput benchmark: samples/s, step time, input share, peak memory.

Runs the real training loop (`carplan_jax.train.train`) on synthetic data for a
few steps per config and prints one JSON object:

    python bench/bench_train.py --configs cpu --steps 20   # (cpu,paper: both)

Per config: `samples_per_s` and `step_time_s` (steady state, first step with
compilation excluded), `input_share` (share of step time the loop waited for the
input pipeline), `producer_s_per_batch` (background-thread time to assemble a
batch from the ready-sample pool), `fresh_scene_s` (time to generate one new
synthetic scene and build its sample: the cost of `train.synthetic_pool=0`),
`compile_s`, `peak_rss_mb` (host) and `peak_device_mb` (when the backend
reports it).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import resource
import sys
import tempfile
import time

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from carplan_jax import config as _config  # noqa: E402
from carplan_jax import data, train  # noqa: E402
from carplan_jax import task as task_lib  # noqa: E402


def _peak_device_mb() -> float | None:
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001 (not every backend reports)
        return None
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def bench_config(name: str, steps: int, overrides: list[str], cache_dir: str) -> dict:
    """Benchmarks one config; returns its JSON record."""
    cfg = _config.load_config(name, overrides)
    tcfg = train.train_config(cfg)
    pool = max(tcfg.batch_size, 2 * jax.device_count())
    cfg = _config.load_config(
        name,
        [
            f"train.synthetic_pool={pool}",
            # A small pool, not the run's sample store; no closed-loop validation.
            "train.train_samples=0",
            "train.closed_loop_every=0",
            "train.eval_every=0",
            "train.ckpt_every=0",
            "train.eval_size=0",
            "train.export_policy=false",
            f"train.cache_dir={cache_dir}",
            f"train.num_steps={max(steps + 1, 2)}",
            *overrides,
        ],
    )
    tcfg = train.train_config(cfg)
    t0 = time.perf_counter()
    task = task_lib.make_task(cfg)
    pool_s = time.perf_counter() - t0

    # Fresh-scene cost: one new scene generated and turned into a sample.
    builder = data.SampleBuilder(cfg.features, chunk=1)
    builder(data.generate_states([data.HOLDOUT_SIZE + 10_000_000]))  # compile
    t0 = time.perf_counter()
    n_fresh = 3
    for i in range(n_fresh):
        builder(data.generate_states([data.HOLDOUT_SIZE + 10_000_001 + i]))
    fresh_s = (time.perf_counter() - t0) / n_fresh

    with tempfile.TemporaryDirectory() as workdir:
        t0 = time.perf_counter()
        summary = train.train(
            cfg, workdir, task=task, progress=False, stop_after=steps + 1
        )
        wall = time.perf_counter() - t0
    timed = summary["step_time_s"] or float("nan")
    compile_s = wall - timed * steps
    return {
        "config": name,
        "batch_size": tcfg.batch_size,
        "steps_timed": steps,
        "samples_per_s": summary["samples_per_s"],
        "step_time_s": summary["step_time_s"],
        "input_share": summary["input_share"],
        "producer_s_per_batch": summary["producer_s_per_batch"],
        "fresh_scene_s": fresh_s,
        "fresh_input_share_estimate": (fresh_s * tcfg.batch_size)
        / (fresh_s * tcfg.batch_size + timed),
        "pool_build_s": pool_s,
        "compile_and_first_step_s": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_device_mb": _peak_device_mb(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", default="cpu")
    p.add_argument("--steps", type=int, default=20, help="timed steps per config")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--cache-dir", default="", help="sample cache ('' = default)")
    p.add_argument("--out", default="", help="also write the JSON here")
    args = p.parse_args(argv)
    results = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "num_devices": jax.device_count(),
        "cpu_count": __import__("os").cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "configs": [],
    }
    for name in args.configs.split(","):
        results["configs"].append(
            bench_config(name.strip(), args.steps, args.overrides, args.cache_dir)
        )
        print(json.dumps(results["configs"][-1]), file=sys.stderr)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
