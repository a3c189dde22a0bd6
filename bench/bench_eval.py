"""Wall time of `carplan eval` itself, this checkout against another revision.

Runs the real command, `carplan eval --checkpoint C --data synthetic-val --num N
--agents idm --baselines "" --no-breakdown --gifs 0` (the policy's closed-loop
evaluation: scenes generated, inputs built, rollouts, scoring, results written),
in a child process per (revision, checkpoint), the revisions alternating over
`--rounds`, and reports the command's wall time (imports and compile included),
the evaluation loop's own seconds, scenes/s and, per checkpoint, whether every
scene's AR[95:75] / OR / CR (and every other per-episode value) is the same
under both revisions:

    python bench/bench_eval.py --num 1000 --ref db214f2
    python bench/bench_eval.py --checkpoints checkpoints/carplan_cpu DIR2 --num 256

`--full` runs the command with its defaults instead (five baselines, the
failure breakdown, four GIFs). Prints one JSON object (machine, versions,
load average before and after).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench_train  # noqa: E402


def _run(root: pathlib.Path, checkpoint: str, args, out: pathlib.Path) -> dict:
    """One `carplan eval` in a child process importing `root`'s code."""
    cmd = [
        sys.executable,
        "-m",
        "carplan_jax.cli",
        "eval",
        "--checkpoint",
        checkpoint,
        "--data",
        args.data,
        "--num",
        str(args.num),
        "--agents",
        args.agents,
        "--batch-size",
        str(args.batch_size),
        "--out",
        str(out),
        "--quiet",
    ]
    if not args.full:
        cmd += ["--baselines", "", "--no-breakdown", "--gifs", "0"]
    env = dict(os.environ, PYTHONPATH=str(root))
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode:
        raise RuntimeError(f"carplan eval in {root} failed:\n{res.stderr[-4000:]}")
    payload = json.loads((out / "results.json").read_text())
    runs = [r for r in payload["runs"] if r["name"].startswith("CarPLAN")]
    run = runs[0] if runs else payload["runs"][-1]
    return {
        "wall_s": round(wall, 1),
        "loop_s": round(float(run["seconds"]), 1),
        "scenes_per_s": round(args.num / wall, 2),
        "summary": {k: run["summary"][k] for k in ("AR[95:75]", "OR", "CR")},
    }


def _episodes(out: pathlib.Path) -> dict[str, dict[int, dict]]:
    """`{run: {index: per-episode values}}` from the command's episode logs."""
    logs = {}
    for path in sorted((out / "episodes").glob("*.jsonl")):
        rows = [json.loads(x) for x in path.read_text().splitlines()[1:]]
        logs[path.stem] = {int(r["index"]): r["values"] for r in rows}
    return logs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoints", nargs="+", default=["checkpoints/carplan_cpu"])
    p.add_argument("--data", default="synthetic-val")
    p.add_argument("--num", type=int, default=1000)
    p.add_argument("--agents", default="idm", choices=["idm", "log"])
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--ref", default="", help="also measure this git revision")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--full", action="store_true", help="the command's defaults")
    p.add_argument("--out", default="", help="also write the JSON here")
    args = p.parse_args(argv)
    root = bench_train.ROOT
    checkpoints = [str(pathlib.Path(c).resolve()) for c in args.checkpoints]
    out: dict = {
        "benchmark": "carplan eval wall time",
        "machine": bench_train._machine(),
        "revision": bench_train._revision(root),
        "command": {
            "data": args.data,
            "num": args.num,
            "agents": args.agents,
            "batch_size": args.batch_size,
            "full": args.full,
        },
        "results": [],
    }
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        with (
            bench_train._worktree(args.ref) if args.ref else contextlib.nullcontext()
        ) as ref_root:
            trees = [("this", root)] + ([(args.ref, ref_root)] if args.ref else [])
            times: dict = {}
            logs: dict = {}
            for r in range(args.rounds):
                for name in checkpoints:
                    for tag, tree in trees if r % 2 == 0 else trees[::-1]:
                        run_out = pathlib.Path(tmp, f"{tag}-{r}-{len(times)}")
                        got = _run(tree, name, args, run_out)
                        print(tag, name, json.dumps(got), file=sys.stderr)
                        times.setdefault((name, tag), []).append(got)
                        logs[(name, tag)] = _episodes(run_out)
        for name in checkpoints:
            row: dict = {"checkpoint": os.path.relpath(name, root)}
            for tag, _ in trees:
                runs = times[(name, tag)]
                row[tag] = {
                    "wall_s_median": statistics.median(x["wall_s"] for x in runs),
                    "loop_s_median": statistics.median(x["loop_s"] for x in runs),
                    "summary": runs[-1]["summary"],
                }
            if args.ref:
                ref = row[args.ref]["wall_s_median"]
                row["this_over_ref_wall"] = round(row["this"]["wall_s_median"] / ref, 3)
                row["per_scene_equal"] = logs[(name, "this")] == logs[(name, args.ref)]
            out["results"].append(row)
    out["machine"]["load_average_end"] = os.getloadavg()
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
