"""`waymax-lite` command line: evaluate built-in SDC policies, render scenarios,
compare two evaluations.

  waymax-lite eval --data synthetic-val --num 100 --policies log,stationary \
      --agents idm --out results.json
  waymax-lite eval --data synthetic-val --num 100 --compat waymax
  waymax-lite eval --data "$WOMD/val.tfrecord-*" --out val.json --resume  # after a kill
  waymax-lite eval --data '/data/womd/validation_tfexample.tfrecord-*' --agents log
  waymax-lite render --data synthetic-val --index 3 --out scene.png
  waymax-lite render --data FILE --index 0 --rollout constant_velocity --out ep.gif
  waymax-lite compare new/results.json ref/results.json --run baseline --ref-run CarPLAN
"""

from __future__ import annotations

import argparse
import itertools
import pathlib
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from waymax_lite import datatypes

SYNTHETIC_PREFIX = "synthetic"


def synthetic_split(data: str, num: int | None) -> tuple[str, int]:
    """`(split name, number of scenes)` that `iter_scenarios(data, num)` yields
    for a synthetic `data` (`synthetic` alone is `synthetic-val`)."""
    from waymax_lite import synthetic

    split = "synthetic-val" if data == SYNTHETIC_PREFIX else data
    size = synthetic.get_split(split).size
    count = size if num is None else num if size is None else min(num, size)
    if count is None:
        raise ValueError(f"split {split!r} is unbounded: pass --num")
    return split, count


def iter_scenarios(
    data: str,
    num: int | None,
    max_objects: int | None = None,
    *,
    indexed: bool = False,
    keep: Callable[[int], bool] | None = None,
) -> Iterator[Any]:
    """Unbatched states from a synthetic split name or WOMD files (path or glob).

    Args:
      data: a synthetic split (`synthetic-val`, ...) or WOMD TFRecord path/glob.
      num: at most this many scenarios (the first ones).
      max_objects: WOMD object capacity.
      indexed: yield `(index, state)` pairs.
      keep: `index -> bool`; other scenarios are skipped before they are
        generated or decoded (a process's share, a resume's leftovers).
    """
    if data.startswith(SYNTHETIC_PREFIX):
        from waymax_lite import synthetic

        split, count = synthetic_split(data, num)
        cfg = synthetic.SyntheticConfig()
        for k in range(count):
            if keep is None or keep(k):
                state = synthetic.generate_scenario(split, k, cfg)[0]
                yield (k, state) if indexed else state
        return
    from waymax_lite import config as _config
    from waymax_lite import io

    cfg = _config.DatasetConfig()
    if max_objects is not None:
        cfg = _config.DatasetConfig(max_num_objects=max_objects)
    records = io.iter_records(data, check_crc=cfg.check_crc)
    for k, (path, record, raw) in enumerate(itertools.islice(records, num)):
        if keep is None or keep(k):
            state = io.load_womd_bytes(raw, cfg, path=path, record=record)
            yield (k, state) if indexed else state


def _count(data: str, num: int | None) -> int | None:
    if data.startswith(SYNTHETIC_PREFIX):
        from waymax_lite import synthetic

        split = "synthetic-val" if data == SYNTHETIC_PREFIX else data
        size = synthetic.get_split(split).size
        return num if size is None else size if num is None else min(num, size)
    return num


def episode_dir(episodes_dir: str | None, out: str | None) -> pathlib.Path | None:
    """Where per-scenario logs go: `--episodes-dir`, else next to `--out`."""
    if episodes_dir:
        return pathlib.Path(episodes_dir)
    if out:
        path = pathlib.Path(out)
        return path.with_name(path.stem + ".episodes")
    return None


def episode_log(
    directory: pathlib.Path | None, run: str, resume: bool
) -> pathlib.Path | None:
    """This process's JSON-lines log of one run; removed first unless `resume`."""
    if directory is None:
        return None
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in run)
    if jax.process_count() > 1:
        name += f".p{jax.process_index()}of{jax.process_count()}"
    path = directory / f"{name}.jsonl"
    if not resume and path.exists():
        path.unlink()
    return path


def cmd_eval(args: argparse.Namespace) -> int:
    from waymax_lite import distributed, nuplan, results, rollout, runner

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    for p in policies:
        if p not in runner.BUILTIN_POLICIES:
            print(f"error: unknown policy {p!r}; choose from {runner.BUILTIN_POLICIES}")
            return 2
    modes = ["idm", "log"] if args.agents == "both" else [args.agents]
    distributed.maybe_initialize_distributed()
    # Synthetic scenes are small: generate them once for every policy and mode.
    # WOMD scenes are streamed from disk again for each run (decoding only the
    # ones this process evaluates).
    if args.data.startswith(SYNTHETIC_PREFIX):
        cached = list(iter_scenarios(args.data, args.num))

        def source(keep):
            return ((i, s) for i, s in enumerate(cached) if keep(i))
    else:

        def source(keep):
            return iter_scenarios(args.data, args.num, indexed=True, keep=keep)

    logs = episode_dir(args.episodes_dir, args.out)
    records = []
    for mode in modes:
        cfg = rollout.RolloutConfig(agents=mode, compat=args.compat)
        for policy in policies:
            result = runner.evaluate_policy(
                source,
                runner.builtin_sdc_actor(policy),
                cfg,
                batch_size=args.batch_size,
                progress=not args.quiet,
                total=_count(args.data, args.num),
                description=f"{policy}/{mode}",
                episodes_path=episode_log(logs, f"{policy}-{mode}", args.resume),
                identity={"data": args.data, "num": args.num, "policy": policy},
            )
            records.append(results.run_record(policy, mode, result))
    payload = results.results_payload(
        records,
        command="waymax-lite eval",
        data=args.data,
        num=args.num,
        compat=args.compat,
        meta={"batch_size": args.batch_size},
    )
    cols = (nuplan.CLS_KEY,)
    if jax.process_index() != 0:  # every process holds the full summary
        return 0
    print(results.results_markdown(payload, extra_columns=cols))
    if args.out:
        json_path, md_path = results.write_results(
            args.out, payload, extra_columns=cols
        )
        print(f"wrote {json_path} and {md_path}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from waymax_lite import viz

    states = list(itertools.islice(iter_scenarios(args.data, args.index + 1), None))
    if len(states) <= args.index:
        print(f"error: {args.data} has only {len(states)} scenarios")
        return 2
    state = states[args.index]
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.rollout:
        from waymax_lite import rollout, runner

        cfg = rollout.RolloutConfig(agents=args.agents, compat=args.compat)
        actor = runner.builtin_sdc_actor(args.rollout)
        result = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
        final = jax.tree.map(np.asarray, result.final_state)
        start = time.perf_counter()
        frames = viz.render_rollout(final, t_start=datatypes.CURRENT_INDEX)
        viz.save_gif(frames, out)
        print(
            f"wrote {out} ({len(frames)} frames, {time.perf_counter() - start:.2f} s)"
        )
        return 0
    image = viz.render_state(jax.tree.map(np.asarray, state))
    viz.save_png(image, out)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="waymax-lite", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("eval", help="evaluate built-in SDC policies (AR/OR/CR/PR)")
    ev.add_argument(
        "--data", default="synthetic-val", help="synthetic split or WOMD glob"
    )
    ev.add_argument("--num", type=int, default=None, help="max scenarios")
    ev.add_argument("--policies", default="log,constant_velocity,stationary")
    ev.add_argument("--agents", choices=["idm", "log", "both"], default="idm")
    ev.add_argument(
        "--compat",
        choices=["latentdriver", "waymax"],
        default="latentdriver",
        help="protocol: LatentDriver's (default) or upstream Waymax's behaviour",
    )
    ev.add_argument("--batch-size", type=int, default=32)
    ev.add_argument("--out", default=None, help="results JSON path (+ .md table)")
    ev.add_argument(
        "--episodes-dir",
        default=None,
        help="per-scenario JSON lines, written as the run goes (default: next to "
        "--out, <out>.episodes/)",
    )
    ev.add_argument(
        "--resume",
        action="store_true",
        help="keep the scenarios already in the episode logs (same run only)",
    )
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=cmd_eval)
    rd = sub.add_parser("render", help="render a scenario (PNG) or a rollout (GIF)")
    rd.add_argument("--data", default="synthetic-val")
    rd.add_argument("--index", type=int, default=0)
    rd.add_argument("--rollout", default=None, help="built-in SDC policy to roll out")
    rd.add_argument("--agents", choices=["idm", "log"], default="idm")
    rd.add_argument(
        "--compat", choices=["latentdriver", "waymax"], default="latentdriver"
    )
    rd.add_argument("--out", required=True)
    rd.set_defaults(func=cmd_render)
    cp = sub.add_parser(
        "compare",
        help="paired differences of two results files on the same scenes (95 % CI)",
    )
    cp.add_argument("new", help="results JSON (waymax-lite eval / carplan eval)")
    cp.add_argument("reference", help="results JSON the differences are taken to")
    cp.add_argument("--run", default=None, help="run name in NEW (default: all)")
    cp.add_argument(
        "--ref-run", default=None, help="run name in REFERENCE (default: the same)"
    )
    cp.add_argument("--samples", type=int, default=2000, help="bootstrap draws")
    cp.add_argument("--out", default=None, help="also write the rows as JSON here")
    cp.set_defaults(func=cmd_compare)
    return parser


def cmd_compare(args: argparse.Namespace) -> int:
    """`waymax-lite compare`: paired bootstrap differences of two results files."""
    import json  # noqa: PLC0415

    from waymax_lite import compare, results  # noqa: PLC0415

    rows = compare.compare_results(
        results.read_results(args.new),
        results.read_results(args.reference),
        run=args.run,
        ref_run=args.ref_run,
        num_samples=args.samples,
    )
    print(compare.compare_markdown(rows))
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=1))
        print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `waymax-lite` command."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
