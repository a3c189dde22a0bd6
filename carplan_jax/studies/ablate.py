"""Ablation studies: every variant x seed trained with one recipe, evaluated closed
loop on the same scenes, and tabulated with seed spread and paired bootstrap CIs.

    carplan ablate --table A --config cpu --seeds 0,1,2 --workdir runs/ablate_A
                   [--steps N] [--set k=v ...] [--data synthetic-val] [--num N]
                   [--agents both] [--post-process both] [--variants Baseline,CarPLAN]
                   [--report-only]
                   [--adopt CarPLAN:0=checkpoints/carplan_cpu] [--plots]

Every variant of a table shares the preset, the `--set` overrides, the data,
the schedule (`--steps`) and the seeds; only its own switches differ (`TABLES`).
The budget per run is therefore equal by construction. Layout:

    workdir/<variant>/seed<k>/           a `carplan train` workdir (resumes)
    workdir/<variant>/seed<k>/eval_<agents>.json
                                         closed-loop results (waymax_lite.results
                                         schema, per-scenario values) of the policy
                                         selected by the run's own validation
    workdir/<variant>/seed<k>/eval_<agents>_pp.json
                                         the same policy with the hybrid
                                         post-processing (`--post-process`)
    workdir/<variant>/cost.json          params, FLOPs, plans/s (`cost.policy_cost`)
    workdir/table.md, table.json         the table

A killed study resumes: a finished training (`train_summary.json`) or
evaluation file is never recomputed, an unfinished training resumes from its
last checkpoint. Cells run seed by seed (every variant at seed 0, then at seed
1, ...), so a study stopped part-way still compares every variant. A run
trained before with exactly the cell's config (an exported `carplan train` run:
`config.json`, `params/`, its `train_log.jsonl`) can be adopted as that cell
instead of being trained again (`adopt_run`; any config difference is an error
naming the keys). Differences to the table's reference variant come with a
95 % paired bootstrap interval over scenes (seeds resampled too, see
`paired_bootstrap`), so the verdict reflects both scene and training noise.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from collections.abc import Mapping, Sequence
from typing import Any

from carplan_jax.studies.adopt import adopt_run, write_json
from carplan_jax.studies.cell_eval import (
    POST_PROCESS_CHOICES,
    eval_modes,
    evaluate_run,
    lazy_scenarios,
    post_process_note,
    selected_open_loop,
)
from carplan_jax.studies.tables import (
    MODE_NAMES,
    Table,
    slug,
    summarize,
    table_markdown,
)
from waymax_lite.compare import paired_bootstrap

__all__ = [
    "TABLES",
    "Table",
    "adopt_run",
    "paired_bootstrap",
    "run_ablation",
    "write_plots",
    "summarize",
    "table_markdown",
]


_CMD = ("model.use_dpe=true", "model.use_sse=true")
TABLES: dict[str, Table] = {
    # The paper's Waymax ablation (its Table III): PLUTO-style baseline, DPE, CMD.
    "A": Table(
        "DPE and CMD (the paper's Waymax ablation)",
        "Baseline",
        {
            "Baseline": ("model.use_dpe=false", "model.use_sse=false"),
            "+DPE": ("model.use_dpe=true", "model.use_sse=false"),
            "+CMD": ("model.use_dpe=false", "model.use_sse=true"),
            "CarPLAN": _CMD,
        },
    ),
    # CMD design (a subset of the paper's Tables IV-VI), all with DPE.
    "B": Table(
        "CMD design (router input, top-K, shared and routed experts)",
        "CarPLAN",
        {
            "CarPLAN": _CMD,
            "plain-query router": (*_CMD, "model.router=mlp"),
            "top-1": (*_CMD, "model.top_k=1"),
            "no shared experts": (*_CMD, "model.num_shared_experts=0"),
            "4 experts": (*_CMD, "model.num_experts=4"),
            "16 experts": (*_CMD, "model.num_experts=16"),
        },
    ),
}


def _run_config(
    table: Table, name: str, seed: int, config: str, shared: Sequence[str]
) -> tuple[list[str], Any]:
    """The overrides and the config of one cell (variant x seed)."""
    from carplan_jax import config as _config  # noqa: PLC0415

    sets = [*shared, *table.variants[name], f"train.seed={seed}"]
    return sets, _config.load_config(config, sets)


def run_ablation(
    table: Table | str,
    workdir: str | pathlib.Path,
    *,
    config: str = "cpu",
    overrides: Sequence[str] = (),
    seeds: Sequence[int] = (0, 1, 2),
    variants: Sequence[str] | None = None,
    steps: int | None = None,
    data: str = "synthetic-val",
    num: int | None = None,
    agents: Sequence[str] = ("idm", "log"),
    post_process: str = "both",
    batch_size: int = 16,
    cost_seconds: float = 2.0,
    report_only: bool = False,
    progress: bool = True,
    adopt: Mapping[tuple[str, int], str | pathlib.Path] | None = None,
    plots: bool = False,
) -> dict[str, Any]:
    """Trains, evaluates and tabulates one ablation table (resumable).

    Args:
      table: a `Table` or a key of `TABLES`.
      workdir: study directory (see the module docstring for its layout).
      config: preset or config file every variant starts from.
      overrides: `key=value` overrides shared by every variant (the recipe).
      seeds: training seeds (`train.seed`), the same for every variant.
      variants: a subset of the table's variants (default: all); the reference
        is always included.
      steps: `train.num_steps` for every run (default: the preset's).
      data, num: the closed-loop scenes (synthetic split or WOMD glob).
      agents: sim-agent modes evaluated (`idm` reactive, `log` non-reactive).
      post_process: `off` (the policy alone), `on` (with the hybrid rule-based
        post-processing at its defaults, `PostProcessConfig()`) or `both`;
        post-processed results are the agents modes `<agents>_pp`.
      batch_size: closed-loop evaluation batch.
      cost_seconds: timing window of the plans/s figure (<= 0: parameter
        counts only, no FLOPs or plans/s).
      report_only: tabulate what exists, train and evaluate nothing.
      progress: progress bars.
      adopt: `(variant, seed) -> exported run` used as that cell's training
        instead of training it (`adopt_run`: the run's config must be the
        cell's); ignored for a cell that is already trained.
      plots: also write `forest_<agents>.png` (each variant's paired
        difference to the reference with its interval) and `dev_curves.png`
        (every cell's closed-loop dev curve) into `workdir`.

    Returns:
      The `summarize` output plus `meta` (settings and CPU time spent).
    """
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.evaluation import cost as _cost  # noqa: PLC0415
    from carplan_jax.training import loop as train  # noqa: PLC0415

    if isinstance(table, str):
        if table not in TABLES:
            raise ValueError(f"unknown table {table!r}; choose from {sorted(TABLES)}")
        table = TABLES[table]
    names = list(table.variants) if variants is None else list(variants)
    unknown = [v for v in names if v not in table.variants]
    if unknown:
        raise ValueError(
            f"unknown variants {unknown}; table has {list(table.variants)}"
        )
    if table.reference not in names:
        names.insert(0, table.reference)
    eval_modes_ = eval_modes(agents, post_process)
    adopt = dict(adopt or {})
    stray = [c for c in adopt if c[0] not in names or c[1] not in seeds]
    if stray:
        raise ValueError(f"adopted cells {stray} are not in this study")
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    shared = list(overrides) + ([f"train.num_steps={steps}"] if steps else [])
    scenes = lazy_scenarios(data, num)

    costs: dict[str, dict[str, Any]] = {}
    spent = {"train_s": 0.0, "eval_s": 0.0, "cost_s": 0.0}
    adopted: list[str] = []

    def cell(name: str, seed: int) -> dict[str, Any] | None:
        """Trains (or adopts) and evaluates one variant x seed; None if absent."""
        rdir = workdir / slug(name) / f"seed{seed}"
        sets, cfg = _run_config(table, name, seed, config, shared)
        summary_file = rdir / "train_summary.json"
        if not summary_file.exists() and (name, seed) in adopt and not report_only:
            adopt_run(adopt[(name, seed)], rdir, cfg, sets)
        if not summary_file.exists():
            if report_only:
                return None
            summary = train.train(cfg, rdir, progress=progress)
            if "selected_step" not in summary:  # no closed-loop selection
                _, summary["selected_step"] = train.export_selected_policy(rdir)
            summary["overrides"] = sets
            write_json(summary_file, summary)
        summary = json.loads(summary_file.read_text())
        spent["train_s"] += float(summary.get("wall_s") or 0.0)
        if summary.get("adopted_from"):
            adopted.append(f"{name}/seed{seed} <- {summary['adopted_from']}")
        record: dict[str, Any] = {
            "open_loop": selected_open_loop(rdir, summary),
            "eval": evaluate_run(
                rdir,
                eval_modes_,
                scenes,
                name=name,
                data=data,
                num=num,
                batch_size=batch_size,
                progress=progress,
                description=f"{name}/seed{seed}",
                meta={"variant": name, "seed": seed, "overrides": sets},
                report_only=report_only,
            ),
        }
        for payload in record["eval"].values():
            spent["eval_s"] += float(payload["runs"][0]["seconds"])
        return record

    # Seed-major: a study stopped part-way has every variant at its first seeds
    # (a comparable table) rather than every seed of its first variants.
    runs: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in names}
    for seed in seeds:
        for name in names:
            record = cell(name, seed)
            if record is not None:
                runs[name][seed] = record
    for name in names:
        vdir = workdir / slug(name)
        cost_file = vdir / "cost.json"
        if not cost_file.exists() and not report_only:
            t0 = time.perf_counter()
            cfg = _config.load_config(config, [*shared, *table.variants[name]])
            c = _cost.policy_cost(cfg, seconds=cost_seconds, batches=(1,))
            c["seconds"] = time.perf_counter() - t0
            vdir.mkdir(parents=True, exist_ok=True)
            write_json(cost_file, c)
        if cost_file.exists():
            costs[name] = json.loads(cost_file.read_text())
            spent["cost_s"] += float(costs[name].get("seconds", 0.0))
    runs = {k: v for k, v in runs.items() if v}
    out = summarize(runs, table.reference, costs=costs)
    import jax  # noqa: PLC0415

    out["meta"] = {
        "config": config,
        "overrides (every variant)": " ".join(shared) or "none",
        "seeds": ",".join(str(s) for s in seeds),
        "scenes": f"{data}" + (f" (first {num})" if num else ""),
        "budget per run": f"train.num_steps={steps or 'preset'}, same data, "
        "schedule and seeds for every variant",
        "post-processing": post_process_note(post_process),
        "model selection": "each run's own best checkpoint by its validation "
        "(closed-loop dev AR[95:75] when the preset validates closed loop)",
        "CPU time": f"train {spent['train_s'] / 3600:.2f} h, closed-loop eval "
        f"{spent['eval_s'] / 3600:.2f} h, cost {spent['cost_s'] / 60:.1f} min",
        "machine": f"jax {jax.__version__}, {jax.devices()[0].platform}",
    }
    if adopted:
        out["meta"]["adopted runs (trained before with the same config)"] = "; ".join(
            adopted
        )
    md = table_markdown(out, table, out["meta"])
    (workdir / "table.md").write_text(md)
    write_json(workdir / "table.json", out)
    if plots:
        write_plots(out, table, workdir, seeds)
    return out


def write_plots(
    summary: Mapping[str, Any],
    table: Table,
    workdir: str | pathlib.Path,
    seeds: Sequence[int],
) -> list[pathlib.Path]:
    """The study's pictures in `workdir`: a forest plot per agents mode and the
    cells' dev curves. Returns the files written."""
    from carplan_jax.studies import plots as _plots  # noqa: PLC0415  (matplotlib)

    workdir = pathlib.Path(workdir)
    written = []
    for mode, rows in summary["modes"].items():
        if any(row.get("delta") for row in rows.values()):
            path = workdir / f"forest_{mode}.png"
            title = f"{table.title} ({MODE_NAMES.get(mode, mode)})"
            _plots.forest_plot(summary, mode, path, title=title)
            written.append(path)
    cells = {
        name: {s: workdir / slug(name) / f"seed{s}" for s in seeds}
        for name in table.variants
    }
    path = workdir / "dev_curves.png"
    if _plots.study_curves_plot(cells, path, title=table.title):
        written.append(path)
    return written


def build_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    """Arguments of `carplan ablate` (added to `parser` when given)."""
    ap = parser or argparse.ArgumentParser(prog="carplan ablate", description=__doc__)
    ap.add_argument("--table", choices=sorted(TABLES), required=True)
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--variants", default=None, help="comma-separated subset")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--data", default="synthetic-val")
    ap.add_argument("--num", type=int, default=None)
    ap.add_argument("--agents", choices=["idm", "log", "both"], default="both")
    ap.add_argument(
        "--post-process",
        choices=POST_PROCESS_CHOICES,
        default="both",
        help="evaluate the policy alone, with the hybrid post-processing, or both",
    )
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument(
        "--plots",
        action="store_true",
        help="also write forest_<agents>.png and dev_curves.png into --workdir",
    )
    ap.add_argument(
        "--adopt",
        action="append",
        default=[],
        metavar="VARIANT:SEED=DIR",
        help="use an exported run trained with exactly this cell's config "
        "(e.g. CarPLAN:0=checkpoints/carplan_cpu) instead of training it",
    )
    ap.add_argument("--quiet", action="store_true")
    return ap


def parse_adopt(items: Sequence[str]) -> dict[tuple[str, int], str]:
    """`['CarPLAN:0=DIR', ...]` -> `{('CarPLAN', 0): 'DIR'}`."""
    out = {}
    for item in items:
        cell, sep, path = item.partition("=")
        name, colon, seed = cell.rpartition(":")
        if not (sep and colon and name and path and seed.strip().isdigit()):
            raise ValueError(f"--adopt wants VARIANT:SEED=DIR, got {item!r}")
        out[(name, int(seed))] = path
    return out


def main(args: argparse.Namespace) -> int:
    """Runs `carplan ablate` with parsed arguments and prints the table."""
    out = run_ablation(
        args.table,
        args.workdir,
        config=args.config,
        overrides=args.set,
        seeds=[int(s) for s in args.seeds.split(",") if s],
        variants=args.variants.split(",") if args.variants else None,
        steps=args.steps,
        data=args.data,
        num=args.num,
        agents=("idm", "log") if args.agents == "both" else (args.agents,),
        post_process=args.post_process,
        batch_size=args.batch_size,
        report_only=args.report_only,
        progress=not args.quiet,
        adopt=parse_adopt(args.adopt),
        plots=args.plots,
    )
    print(pathlib.Path(args.workdir, "table.md").read_text())
    return 0 if out["modes"] else 1
