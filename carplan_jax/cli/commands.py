"""The `carplan` command: train, finetune, eval, export, demo, ablate, compare-runs.

carplan train --config cpu --workdir runs/cpu [--set k=v] [--steps N]
carplan finetune --checkpoint runs/cpu --workdir runs/ft  # closed loop, resumes
carplan eval --checkpoint runs/cpu --data synthetic-val [--num N]
             [--agents idm|log|both] [--replan-every 1] [--out runs/cpu/eval]
             [--no-breakdown]   # results.md ends with a failure breakdown
             [--post-process off|on|both]  # hybrid rule-based candidate selection
carplan export runs/cpu [--out DIR] [--step N]  # the dev-selected policy, also of
                                                # a run stopped part-way
carplan demo [--out runs/demo]          # the README's main job, no download
carplan ablate --table A --workdir runs/ablate_A [--seeds 0,1,2] [--steps N]
carplan compare-runs --run NAME=RUN [--run NAME=RUN ...] --out DIR --title T
                     # trained runs on the same scenes, paired intervals
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np

from carplan_jax import paths
from waymax_lite import datatypes, nuplan, results

ROOT = paths.ROOT
SHIPPED_CHECKPOINT = ROOT / "checkpoints" / "carplan_cpu"


class Scenes:
    """The evaluation scenes: a synthetic split generated once, WOMD re-streamed.

    Called with `keep` it is a `runner.evaluate_policy` source of `(index,
    state)` pairs (scenes `keep` rejects are never generated or decoded); `pick`
    fetches a few scenes by index (failure breakdown, GIFs). Synthetic scenes
    are generated when the first evaluation reaches them, so that generating
    them overlaps its rollouts, and kept for the next ones.
    """

    def __init__(self, data: str, num: int | None):
        from waymax_lite import cli as wl_cli

        self.data, self.num = data, num
        self.cached: dict[int, datatypes.SimulatorState] | None = None
        self.total = None
        if data.startswith(wl_cli.SYNTHETIC_PREFIX):
            self.split, self.total = wl_cli.synthetic_split(data, num)
            self.cached = {}

    def __call__(self, keep):
        from waymax_lite import cli as wl_cli

        if self.cached is not None:
            return self._synthetic(keep)
        return wl_cli.iter_scenarios(self.data, self.num, indexed=True, keep=keep)

    def _synthetic(self, keep):
        from waymax_lite import synthetic

        config = synthetic.SyntheticConfig()
        for i in range(self.total):
            if keep(i):
                if i not in self.cached:
                    state = synthetic.generate_scenario(self.split, i, config)[0]
                    self.cached[i] = state
                yield i, self.cached[i]

    def pick(self, indices) -> dict[int, datatypes.SimulatorState]:
        wanted = {int(i) for i in indices}
        return dict(self(lambda i: i in wanted)) if wanted else {}


class _Picked(dict):
    """`{index: state}` of some scenes, sized like the whole evaluation."""

    def __init__(self, states: dict, size: int):
        super().__init__(states)
        self.size = size

    def __len__(self) -> int:
        return self.size


def _modes(agents: str) -> list[str]:
    return ["idm", "log"] if agents == "both" else [agents]


_label = results.run_label


def _pick_gif_scenes(
    episodes: dict, num_bad: int, num_good: int
) -> list[tuple[int, str]]:
    """Worst scenes (collision, offroad, least progress) then a few good ones."""
    n = len(episodes["CR"])
    order = np.lexsort(
        (
            np.asarray(episodes["PR"]),
            -np.asarray(episodes["OR"]),
            -np.asarray(episodes["CR"]),
        )
    )
    picks = []
    for i in order[:num_bad]:
        why = (
            "collision"
            if episodes["CR"][i]
            else "offroad"
            if episodes["OR"][i]
            else "low-progress"
        )
        picks.append((int(i), why))
    good = [i for i in range(n) if episodes["AR[95:75]"][i] >= 1.0]
    for i in good[:num_good]:
        if all(i != p for p, _ in picks):
            picks.append((int(i), "good"))
    return picks


def _post_process_modes(flag: str, sets: Sequence[str] = ()) -> list:
    """`--post-process off|on|both` -> the PostProcessConfigs to run (None = off);
    `sets` are `--pp-set KEY=VALUE` overrides of `PostProcessConfig` (JSON
    values: `consistency_weight=0.3`, `max_plan_accel=null`, `weights=[5,5,4]`)."""
    from carplan_jax import config as _config
    from carplan_jax.evaluation import postprocess

    on = _config.override(postprocess.PostProcessConfig(), sets)
    return {"off": [None], "on": [on], "both": [None, on]}[flag]


def run_eval(args: argparse.Namespace) -> int:
    from carplan_jax import evaluation
    from waymax_lite import cli as wl_cli
    from waymax_lite import distributed

    distributed.maybe_initialize_distributed()
    run_dir = pathlib.Path(args.checkpoint)
    if (run_dir / "policy").is_dir() and (run_dir / "policy_best").is_dir():
        print(
            f"evaluating {run_dir / 'policy'} (the run's last step); the dev-selected "
            f"checkpoint is {run_dir / 'policy_best'}",
            file=sys.stderr,
        )
    loaded, config = evaluation.load_checkpoint(args.checkpoint, predictor=True)
    params, predictor = evaluation.split_params(loaded)
    scenes = Scenes(args.data, args.num)
    if scenes.total == 0:
        print(f"error: no scenarios in {args.data}", file=sys.stderr)
        return 1
    out_dir = pathlib.Path(args.out or pathlib.Path(args.checkpoint) / "eval")
    logs = (
        pathlib.Path(args.episodes_dir) if args.episodes_dir else out_dir / "episodes"
    )
    same = {
        "data": args.data,
        "num": args.num,
        "checkpoint": str(pathlib.Path(args.checkpoint).resolve()),
        "params": _params_digest(params),
        "replan_every": args.replan_every,
        "batch_size": args.batch_size,
    }

    def run_options(run: str, **identity) -> dict:
        return {
            "episodes_path": wl_cli.episode_log(logs, run, args.resume),
            "identity": {**same, "run": run, **identity},
        }

    try:
        pp_modes = _post_process_modes(args.post_process, args.pp_set)
    except ValueError as err:
        print(f"error: --pp-set: {err}", file=sys.stderr)
        return 2
    primary = jax.process_index() == 0
    baselines = [b for b in args.baselines.split(",") if b]
    records, breakdowns = [], []
    carplan_result = None
    for mode in _modes(args.agents):
        for name in baselines:
            res = evaluation.evaluate_baseline(
                name,
                scenes,
                config=config,
                agents=mode,
                batch_size=args.batch_size,
                progress=not args.quiet,
                total=scenes.total,
                **run_options(f"{name}-{mode}"),
            )
            records.append(results.run_record(name, mode, res))
        for pp in pp_modes:
            name = args.label if pp is None else f"{args.label} + post-processing"
            run = f"carplan{'' if pp is None else '_pp'}-{mode}"
            settings = {} if pp is None else {"post_process": dataclasses.asdict(pp)}
            run_params = params
            if pp is not None:
                # The head forecasts the other agents when the export has one.
                forecast = pp.agent_forecast
                if predictor is None or forecast != "predicted":
                    forecast = "constant_velocity"
                settings["agent_forecast_used"] = forecast
                if forecast == "predicted":
                    run_params = {"policy": params, "predictor": predictor}
            res = evaluation.evaluate_carplan(
                run_params,
                config,
                scenes,
                agents=mode,
                replan_every=args.replan_every,
                batch_size=args.batch_size,
                progress=not args.quiet,
                total=scenes.total,
                description=f"{name}/{mode}",
                post_process=pp,
                # A resumed log must come from the same post-processing settings.
                **run_options(run, **settings),
            )
            extra = dict(settings)
            if not args.no_breakdown and primary:
                ep = res.episodes
                failed = np.flatnonzero((ep["OR"] > 0) | (ep["CR"] > 0))
                picked = _Picked(scenes.pick(failed), len(res.scenario_ids))
                fails = evaluation.failure_breakdown(
                    run_params,
                    config,
                    picked,
                    res,
                    agents=mode,
                    replan_every=args.replan_every,
                    batch_size=args.batch_size,
                    post_process=pp,
                )
                extra["failures"] = fails
                breakdowns.append(
                    evaluation.failure_table(
                        fails, len(res.scenario_ids), _label(name, mode)
                    )
                )
            records.append(results.run_record(name, mode, res, extra=extra))
            if pp is None or carplan_result is None:
                carplan_result = res
    if not primary:  # every process holds the full results; one writes them
        return 0
    payload = results.results_payload(
        records,
        command="carplan eval",
        data=args.data,
        num=args.num,
        meta={
            "checkpoint": str(args.checkpoint),
            "replan_every": args.replan_every,
            "batch_size": args.batch_size,
        },
    )
    appendix = "".join(breakdowns)
    cols = (nuplan.CLS_KEY,)
    print(results.results_markdown(payload, extra_columns=cols) + appendix)
    json_path, md_path = results.write_results(
        out_dir / "results.json", payload, extra_columns=cols, appendix=appendix
    )
    gifs = []
    if args.gifs > 0:
        picks = _pick_gif_scenes(
            carplan_result.episodes, args.gifs, max(1, args.gifs // 2)
        )
        states = scenes.pick([i for i, _ in picks])
        for i, why in picks:
            sid = carplan_result.scenario_ids[i]
            path = out_dir / f"{why}_{sid}.gif"
            evaluation.render_episode_gif(
                params,
                config,
                states[i],
                path,
                agents=_modes(args.agents)[-1],
                replan_every=args.replan_every,
                title=f"{sid} {why}",
            )
            gifs.append(str(path))
    print(f"wrote {json_path}, {md_path}" + (f" and {len(gifs)} GIFs" if gifs else ""))
    return 0


def _params_digest(params) -> str:
    """A short hash of the params' bytes (an episode log belongs to one model)."""
    import hashlib

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:16]


def run_export(args: argparse.Namespace) -> int:
    """Exports a run's selected (or a given) checkpoint as a policy directory."""
    from carplan_jax.training import loop as train

    workdir = pathlib.Path(args.workdir)
    try:
        path, step = train.export_selected_policy(workdir, args.out, step=args.step)
    except train.TrainingError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    how = "requested" if args.step is not None else "selected"
    val = train.logged_validation(workdir, step)
    keys = ("dev/AR[95:75]", "dev/OR", "dev/CR", "val/ade", "val/fde")
    shown = ", ".join(f"{k} {val[k]:.2f}" for k in keys if k in val)
    print(f"exported step {step} ({how}{': ' + shown if shown else ''}) to {path}")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """Train briefly (or use the shipped checkpoint), evaluate, print, write a GIF."""
    from carplan_jax.cli import train as train_cli

    out = pathlib.Path(args.out)
    start = time.perf_counter()
    if args.train_steps == 0 and SHIPPED_CHECKPOINT.exists():
        checkpoint = SHIPPED_CHECKPOINT
        print(f"using the shipped checkpoint {checkpoint} (see its COMMAND file)")
    else:
        steps = args.train_steps or 150
        workdir = out / "train"
        print(f"training the {args.config} config for {steps} steps in {workdir}")
        # A small scene pool keeps a fresh machine's demo to a few minutes.
        quick = ["train.synthetic_pool=128", "train.eval_size=16", "train.eval_every=0"]
        rc = train_cli.main(
            ["--config", args.config, "--workdir", str(workdir), "--steps", str(steps)]
            + sum((["--set", s] for s in quick + list(args.set)), [])
        )
        if rc != 0:
            return rc
        checkpoint = workdir
    eval_args = argparse.Namespace(
        checkpoint=str(checkpoint),
        data="synthetic-val",
        num=args.num,
        agents="idm",
        replan_every=1,
        label="CarPLAN",
        baselines="log,log_plan,constant_velocity,stationary,idm_route",
        no_breakdown=False,
        post_process=args.post_process,
        pp_set=[],
        batch_size=args.batch_size,
        out=str(out / "eval"),
        episodes_dir=None,
        resume=False,
        gifs=1,
        quiet=args.quiet,
    )
    rc = run_eval(eval_args)
    print(f"demo finished in {time.perf_counter() - start:.0f} s")
    return rc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="carplan", description="CarPLAN in JAX")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser(
        "train", help="train CarPLAN (see `carplan train -h`)", add_help=False
    )
    sub.add_parser(
        "finetune",
        help="closed-loop fine-tuning (see `carplan finetune -h`)",
        add_help=False,
    )
    ev = sub.add_parser("eval", help="closed-loop evaluation next to baselines")
    ev.add_argument(
        "--checkpoint", required=True, help="runs/<name> or a policy export"
    )
    ev.add_argument(
        "--data", default="synthetic-val", help="synthetic split or WOMD glob"
    )
    ev.add_argument("--num", type=int, default=None)
    ev.add_argument("--agents", choices=["idm", "log", "both"], default="idm")
    ev.add_argument("--replan-every", type=int, default=1)
    ev.add_argument(
        "--label",
        default="CarPLAN",
        help="the checkpoint's row name in the tables, e.g. baseline "
        "(post-processing adds ' + post-processing')",
    )
    ev.add_argument(
        "--baselines", default="log,log_plan,constant_velocity,stationary,idm_route"
    )
    ev.add_argument(
        "--no-breakdown",
        action="store_true",
        help="skip the per-failure breakdown (it re-runs the failed episodes)",
    )
    ev.add_argument(
        "--post-process",
        choices=["off", "on", "both"],
        default="off",
        help="hybrid rule-based selection among the top candidates (both: a row each)",
    )
    ev.add_argument(
        "--pp-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a PostProcessConfig field, e.g. consistency_weight=0.3 "
        "(repeatable; JSON values, null = None)",
    )
    ev.add_argument("--batch-size", type=int, default=16)
    ev.add_argument("--gifs", type=int, default=4, help="worst scenes rendered as GIFs")
    ev.add_argument("--out", default=None)
    ev.add_argument(
        "--episodes-dir",
        default=None,
        help="per-scenario JSON lines of every run, written as it goes "
        "(default: <out>/episodes)",
    )
    ev.add_argument(
        "--resume",
        action="store_true",
        help="keep the scenarios already in the episode logs (same runs only)",
    )
    ev.add_argument("--quiet", action="store_true")
    ex = sub.add_parser(
        "export",
        help="export a run's dev-selected (or a given) checkpoint as a policy, "
        "also of a run stopped part-way",
    )
    ex.add_argument("workdir", help="a `carplan train` workdir")
    ex.add_argument("--out", default=None, help="default: <workdir>/policy_best")
    ex.add_argument(
        "--step", type=int, default=None, help="a kept checkpoint's step instead"
    )
    demo = sub.add_parser("demo", help="train briefly, evaluate, write a GIF")
    demo.add_argument("--out", default="runs/demo")
    demo.add_argument("--config", default="cpu")
    demo.add_argument(
        "--train-steps",
        type=int,
        default=0,
        help="0 = use the shipped checkpoint when present",
    )
    demo.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    demo.add_argument("--num", type=int, default=32, help="synthetic-val scenes")
    demo.add_argument("--batch-size", type=int, default=16)
    demo.add_argument("--post-process", choices=["off", "on", "both"], default="both")
    demo.add_argument("--quiet", action="store_true")
    from carplan_jax.studies import ablate  # noqa: PLC0415

    ablate.build_parser(
        sub.add_parser("ablate", help="ablation study: variants x seeds, one table")
    )
    from carplan_jax.studies import compare_runs  # noqa: PLC0415

    compare_runs.build_parser(
        sub.add_parser(
            "compare-runs",
            help="trained runs on the same scenes, with paired intervals",
        )
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `carplan` command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":
        from carplan_jax.cli import train as train_cli

        return train_cli.main(argv[1:])
    if argv and argv[0] == "finetune":
        from carplan_jax.cli import finetune as finetune_cli

        return finetune_cli.main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        if args.command == "eval":
            return run_eval(args)
        if args.command == "export":
            return run_export(args)
        if args.command == "ablate":
            from carplan_jax.studies import ablate  # noqa: PLC0415

            return ablate.main(args)
        if args.command == "compare-runs":
            from carplan_jax.studies import compare_runs  # noqa: PLC0415

            return compare_runs.main(args)
        return run_demo(args)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
