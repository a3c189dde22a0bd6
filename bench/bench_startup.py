"""Start-up benchmark: how long a fresh `tiny` run takes to reach its first step.

Runs `carplan train --config tiny --steps 4` in a new process on a fresh sample
cache and a fresh run directory, as a user's first run on a new clone does, and
prints one JSON object:

    python bench/bench_startup.py --repeat 2
    python bench/bench_startup.py --repeat 2 --peer /path/to/other/checkout

`first_step_s`: from the process start until the run's log holds step 1 (the
imports, the data, the init and the train step's compile); `total_s`: until
the process exits (4 steps, the final open- and closed-loop validation and the
export). With `--peer`, the same command runs from another checkout (an older
commit, say) alternately with this one, and `ratio` gives peer / this of the
medians: the same machine in the same minutes, so the ratio is the figure to
compare, not the seconds.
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
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _first_step_logged(log: pathlib.Path) -> bool:
    if not log.exists():
        return False
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:  # a line being written
            continue
        if entry.get("event") == "train" and entry.get("step", 0) >= 1:
            return True
    return False


def time_tiny_start(src: pathlib.Path, steps: int = 4) -> dict[str, float]:
    """`{'first_step_s', 'total_s'}` of one fresh `tiny` run of the checkout `src`."""
    with tempfile.TemporaryDirectory(prefix="bench_startup") as tmp:
        run = pathlib.Path(tmp) / "run"
        cmd = [
            sys.executable,
            "-m",
            "carplan_jax.cli",
            "train",
            "--config",
            "tiny",
            "--steps",
            str(steps),
            "--workdir",
            str(run),
            "--no-progress",
            "--set",
            f"train.cache_dir={tmp}/cache",
        ]
        env = dict(os.environ, PYTHONPATH=str(src))
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd, cwd=src, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        first = None
        while proc.poll() is None:
            if first is None and _first_step_logged(run / "log.jsonl"):
                first = time.perf_counter() - t0
            time.sleep(0.05)
        total = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(
                f"{' '.join(cmd)} failed in {src}:\n{proc.stderr.read().decode()}"
            )
        if first is None and _first_step_logged(run / "log.jsonl"):
            first = total
    return {"first_step_s": first, "total_s": total}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=1, help="runs per checkout")
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--peer", type=pathlib.Path, help="another checkout to compare")
    args = p.parse_args(argv)
    srcs = {"this": ROOT}
    if args.peer is not None:
        srcs["peer"] = args.peer.resolve()
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in srcs}
    for _ in range(args.repeat):
        for name, src in srcs.items():  # alternately: same conditions
            runs[name].append(time_tiny_start(src, args.steps))
    # Imported after the timed runs: this process stays light while they run.
    from carplan_jax.training.provenance import cpu_model  # noqa: PLC0415

    out: dict[str, object] = {
        "machine": cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    for name, rs in runs.items():
        out[name] = {
            "src": str(srcs[name]),
            "runs": rs,
            "first_step_s": statistics.median(r["first_step_s"] for r in rs),
            "total_s": statistics.median(r["total_s"] for r in rs),
        }
    if "peer" in runs:
        out["ratio"] = {
            k: out["peer"][k] / out["this"][k] for k in ("first_step_s", "total_s")
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
