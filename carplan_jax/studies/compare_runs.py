"""Trained runs side by side: closed-loop results with paired intervals.

    carplan compare-runs --out docs/results/finetune --title "..." \\
        --run imitation=RUN --run "imitation + 3,000 steps=RUN" \\
        --run fine-tuned=RUN [--reference imitation] [--agents both]
        [--post-process both] [--data synthetic-val] [--num N] [--plots]
        [--gifs K]

Each RUN is a run directory with the policy it selected on dev
(`policy_best/`): a `carplan train` or `carplan finetune` workdir, or an
ablation cell. Its policy is evaluated in every agents mode (`cell_eval`;
`RUN/eval_<key>.json`, kept, so a killed comparison resumes and a run
evaluated by another study is not evaluated again) and every run is compared
with the reference run (the first `--run` unless `--reference` says) on the
same scenes: mean per run and the difference to the reference with a 95 %
paired bootstrap interval over scenes (`tables.summarize`, one seed per run).
Writes into `--out`: `table.md`, `table.json`, with `--plots` a forest plot per
agents mode (`forest_<key>.png`) and the runs' closed-loop dev curves
(`dev_curves.png`, `dev_curves.md`), and per run `<slug>/`: its results files
and records (`log.jsonl`, `config.json`, `train_summary.json`,
`finetune.json`, `rounds.json` where the run has them), unless the run lives
beside `--out` already (a committed study's cell in the same results folder);
with `--gifs K`, `gifs/`: per run, K scenes the reference fails and the run
drives, rendered for both (a GIF that exists is not rendered again).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from carplan_jax.studies.adopt import write_json
from carplan_jax.studies.cell_eval import (
    POST_PROCESS_CHOICES,
    eval_modes,
    evaluate_run,
    lazy_scenarios,
    post_process_note,
    selected_open_loop,
)
from carplan_jax.studies.tables import Table, slug, summarize, table_markdown

__all__ = [
    "RECORD_FILES",
    "build_parser",
    "compare_runs",
    "fixed_scenes",
    "main",
    "parse_runs",
]

# What a run's folder under `--out` keeps next to its results files.
RECORD_FILES = (
    "log.jsonl",
    "config.json",
    "train_summary.json",
    "finetune.json",
    "rounds.json",
)


def _summary(run_dir: pathlib.Path) -> dict[str, Any]:
    path = run_dir / "train_summary.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _publish(run_dir: pathlib.Path, dest: pathlib.Path) -> None:
    """Copies a run's results files and records into `dest`, unless the run
    already lives under `dest`'s grandparent (e.g. a committed ablation cell
    next to the comparison's folder in `docs/results`)."""
    if run_dir.resolve().is_relative_to(dest.parent.parent.resolve()):
        return
    dest.mkdir(parents=True, exist_ok=True)
    for path in [
        *sorted(run_dir.glob("eval_*.json")),
        *map(run_dir.joinpath, RECORD_FILES),
    ]:
        if path.is_file():
            shutil.copy2(path, dest / path.name)


def compare_runs(
    runs: Mapping[str, str | pathlib.Path],
    out: str | pathlib.Path,
    *,
    title: str,
    reference: str | None = None,
    agents: Sequence[str] = ("idm", "log"),
    post_process: str = "both",
    data: str = "synthetic-val",
    num: int | None = None,
    batch_size: int = 16,
    progress: bool = True,
    report_only: bool = False,
    plots: bool = False,
    gifs: int = 0,
) -> dict[str, Any]:
    """Evaluates (where not yet done) and tabulates `runs` against `reference`.

    Args:
      runs: `name -> run directory` (with `policy_best/`), in table order.
      out: where the table, the pictures and the runs' records go.
      title: the table's title.
      reference: the run the others are compared with (default: the first).
      agents: agents modes (`idm` reactive, `log` non-reactive).
      post_process: `off`, `on` or `both` (`cell_eval.eval_modes`).
      data, num: the scenes (every run on the same ones).
      batch_size: closed-loop evaluation batch.
      progress: progress bars.
      report_only: tabulate the results files that exist, evaluate nothing.
      plots: also write the forest plots and the dev curves.
      gifs: per run, up to this many scenes the reference fails (collision or
        off-road, reactive) and the run drives without either, largest AR gain
        first, rendered as GIFs of both runs (`out/gifs/`).

    Returns:
      The `tables.summarize` output plus `meta`.

    Raises:
      ValueError: no runs, an unknown reference, a run without `policy_best/`
        (when it must be evaluated), or runs evaluated on other scenes.
    """
    if not runs:
        raise ValueError("compare_runs needs at least one run")
    names = list(runs)
    reference = names[0] if reference is None else reference
    if reference not in runs:
        raise ValueError(f"reference {reference!r} is not one of the runs {names}")
    modes = eval_modes(agents, post_process)
    dirs = {name: pathlib.Path(path).absolute() for name, path in runs.items()}
    missing = [
        f"{name} ({d})"
        for name, d in dirs.items()
        if not (d / "policy_best").is_dir()
        and not all((d / f"eval_{key}.json").exists() for key, _, _ in modes)
    ]
    if missing and not report_only:
        raise ValueError(
            "runs without a selected policy (policy_best/) to evaluate: "
            + ", ".join(missing)
        )
    out = pathlib.Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    scenes = lazy_scenarios(data, num)

    records: dict[str, dict[int, dict[str, Any]]] = {}
    for name, run_dir in dirs.items():
        evals = evaluate_run(
            run_dir,
            modes,
            scenes,
            name=name,
            data=data,
            num=num,
            batch_size=batch_size,
            progress=progress,
            command="carplan compare-runs",
            meta={"run": str(run_dir)},
            report_only=report_only,
        )
        _publish(run_dir, out / slug(name))
        if evals:
            records[name] = {
                0: {
                    "eval": evals,
                    "open_loop": selected_open_loop(run_dir, _summary(run_dir)),
                }
            }
    if reference not in records:
        raise ValueError(f"the reference run {reference!r} has no results yet")
    table = Table(title, reference, {name: () for name in records})
    summary = summarize(records, reference)
    import jax  # noqa: PLC0415

    summary["meta"] = {
        "runs": "; ".join(f"{name}: {os.path.relpath(dirs[name])}" for name in records),
        "scenes": f"{data}" + (f" (first {num})" if num else ""),
        "post-processing": post_process_note(post_process),
        "model selection": "each run's own dev-selected policy (policy_best)",
        "machine": f"jax {jax.__version__}, {jax.devices()[0].platform}",
    }
    md = table_markdown(summary, table, summary["meta"], kind="Comparison")
    (out / "table.md").write_text(md)
    if gifs > 0:
        summary["gifs"] = _gifs(records, reference, dirs, out / "gifs", gifs, scenes)
    write_json(out / "table.json", summary)
    if plots:
        _plots(summary, table, dirs, out)
    return summary


def fixed_scenes(
    reference: Mapping[str, Any], other: Mapping[str, Any], limit: int
) -> list[int]:
    """Scene indices the `reference` results fail (CR or OR) and `other`'s drive
    without either, the largest AR[95:75] gain first (at most `limit`)."""
    import numpy as np  # noqa: PLC0415

    ref, new = reference["runs"][0]["per_scenario"], other["runs"][0]["per_scenario"]
    if list(ref["scenario_id"]) != list(new["scenario_id"]):
        raise ValueError("the two results cover other scenes")
    failed = (np.asarray(ref["CR"]) > 0) | (np.asarray(ref["OR"]) > 0)
    clean = (np.asarray(new["CR"]) == 0) & (np.asarray(new["OR"]) == 0)
    gain = np.asarray(new["AR[95:75]"], float) - np.asarray(ref["AR[95:75]"], float)
    picked = np.flatnonzero(failed & clean)
    picked = picked[np.argsort(-gain[picked], kind="stable")]
    return [int(i) for i in picked[:limit]]


def _gifs(
    records: Mapping[str, Mapping[int, Mapping[str, Any]]],
    reference: str,
    dirs: Mapping[str, pathlib.Path],
    out: pathlib.Path,
    limit: int,
    scenes,
) -> list[dict[str, Any]]:
    from carplan_jax import evaluation  # noqa: PLC0415

    mode = "idm" if "idm" in records[reference][0]["eval"] else None
    if mode is None:
        return []
    out.mkdir(parents=True, exist_ok=True)
    ref_eval = records[reference][0]["eval"][mode]
    loaded = {}
    written = []
    for name, rec in records.items():
        if name == reference or mode not in rec[0]["eval"]:
            continue
        ids = ref_eval["runs"][0]["per_scenario"]["scenario_id"]
        for i in fixed_scenes(ref_eval, rec[0]["eval"][mode], limit):
            sid = str(ids[i])
            entry = {"scenario_id": sid, "run": name, "files": {}}
            for who in (reference, name):
                path = out / f"{slug(sid)}_{slug(who)}.gif"
                entry["files"][who] = str(path.relative_to(out.parent))
                if path.exists():  # rendered before (a resumed comparison)
                    continue
                if who not in loaded:
                    loaded[who] = evaluation.load_checkpoint(dirs[who] / "policy_best")
                params, cfg = loaded[who]
                evaluation.render_episode_gif(
                    params, cfg, scenes()[i], path, agents=mode, title=f"{who} {sid}"
                )
            written.append(entry)
    return written


def _plots(
    summary: Mapping[str, Any],
    table: Table,
    dirs: Mapping[str, pathlib.Path],
    out: pathlib.Path,
) -> None:
    from carplan_jax.studies import curves, plots  # noqa: PLC0415
    from carplan_jax.studies.tables import MODE_NAMES  # noqa: PLC0415

    for mode, rows in summary["modes"].items():
        if any(row.get("delta") for row in rows.values()):
            plots.forest_plot(
                summary,
                mode,
                out / f"forest_{mode}.png",
                title=f"{table.title} ({MODE_NAMES.get(mode, mode)})",
            )
    found = {}
    for name in table.variants:
        try:
            curve = curves.dev_curve(dirs[name])
        except FileNotFoundError:
            continue
        if curve:
            found[name] = curve
    # The reference's own steps (e.g. the training a fine-tuning started from)
    # are not the others' steps: it is drawn as the level it was selected at.
    ref_curve = found.pop(table.reference, None)
    levels, note = {}, ""
    if ref_curve:
        best = curves.best_step(ref_curve)
        row = next(r for r in ref_curve if r["step"] == best)
        value = row[curves.DEV_KEYS[0]]
        levels[f"{table.reference} (its selected step {best})"] = value
        note = (
            f"\n{table.reference}: dev AR[95:75] {value:.2f} at its selected step "
            f"{best} (its own training's steps; the dashed line in dev_curves.png).\n"
        )
    if found:
        (out / "dev_curves.md").write_text(curves.curves_markdown(found) + note)
        curves.plot_curves(found, out / "dev_curves.png", levels=levels)


def parse_runs(items: Sequence[str]) -> dict[str, str]:
    """`['NAME=DIR', ...]` -> `{NAME: DIR}` in order (names unique)."""
    runs: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not (sep and name.strip() and path):
            raise ValueError(f"--run wants NAME=DIR, got {item!r}")
        if name in runs:
            raise ValueError(f"run name {name!r} given twice")
        runs[name] = path
    return runs


def build_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    """Arguments of `carplan compare-runs` (added to `parser` when given)."""
    ap = parser or argparse.ArgumentParser(
        prog="carplan compare-runs", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--run", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", required=True)
    ap.add_argument("--reference", default=None, help="default: the first --run")
    ap.add_argument("--agents", choices=["idm", "log", "both"], default="both")
    ap.add_argument("--post-process", choices=POST_PROCESS_CHOICES, default="both")
    ap.add_argument("--data", default="synthetic-val")
    ap.add_argument("--num", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--plots", action="store_true")
    ap.add_argument(
        "--gifs",
        type=int,
        default=0,
        help="per run, GIFs of this many scenes the reference fails and it drives",
    )
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(args: argparse.Namespace | Sequence[str] | None = None) -> int:
    """Runs `carplan compare-runs` and prints the table; 2 for bad arguments."""
    if not isinstance(args, argparse.Namespace):
        args = build_parser().parse_args(args)
    try:
        compare_runs(
            parse_runs(args.run),
            args.out,
            title=args.title,
            reference=args.reference,
            agents=("idm", "log") if args.agents == "both" else (args.agents,),
            post_process=args.post_process,
            data=args.data,
            num=args.num,
            batch_size=args.batch_size,
            progress=not args.quiet,
            report_only=args.report_only,
            plots=args.plots,
            gifs=args.gifs,
        )
    except ValueError as e:
        print(f"carplan compare-runs: {e}", file=sys.stderr)
        return 2
    print(pathlib.Path(args.out, "table.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
