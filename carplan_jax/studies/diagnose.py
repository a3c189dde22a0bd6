"""What DPE and CMD do inside the trained models of an ablation study.

    python -m carplan_jax.studies.diagnose --study runs/ablate_A --table A
           [--scenes 256] [--out DIR]

For every cell `<variant>/seed<k>/` of a `carplan ablate` study:

- **closed-loop AR per scene class**, from the cell's `eval_<agents>.json`:
  AR[95:75] by synthetic layout (straight, curve, s_bend, merge, four_way,
  t_junction, roundabout) and by intention class;
- **DPE** (cells trained with DPE): the DispHead's displacement error on
  `synthetic-dev` samples at the selected checkpoint, for agents and map
  elements (mean over valid future steps, and at the horizon, in m);
- **a linear probe** (every cell): ridge regression from the encoder's
  `[F_av ; F_j]` token pairs to the displacement targets, fitted on the first
  half of the scenes and scored on the second (R^2 and the mean error in m):
  whether the encoder's tokens carry the displacement, with or without DPE's
  loss;
- **the router** (cells with CMD): per MoE layer, each routed expert's share of
  the valid queries' top-K slots, and how much the top-1 expert tells about
  the scene's layout and intention class (I(expert; class) / H(class), 0: the
  expert says nothing about the class, 1: it determines it).

The open-loop parts use the first `--scenes` `synthetic-dev` scenes at their
current step (`synthetic-val` and `synthetic-test` are not read). Writes
`diagnosis.json` and `diagnosis.md` into `--out` (default: the study). The
numbers themselves are `studies.probes`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from carplan_jax.studies.probes import (
    displacement_error,
    per_class_ar,
    probe_displacement,
    router_statistics,
)
from carplan_jax.studies.tables import MODE_NAMES, Table, slug
from waymax_lite import evaluation

__all__ = ["diagnose_cell", "diagnose_study", "diagnosis_markdown"]


def _cell_params(run_dir: pathlib.Path) -> tuple[dict[str, Any], Any, int | None]:
    """`({'policy', 'disp_head'?}, config, step)` of a cell's selected checkpoint.

    The training checkpoint (with the DispHead) when it is still kept, else the
    exported policy alone.
    """
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import policy  # noqa: PLC0415
    from carplan_jax.training import loop  # noqa: PLC0415

    summary_file = run_dir / "train_summary.json"
    step = None
    if summary_file.exists():
        step = json.loads(summary_file.read_text()).get("selected_step")
    if step is not None:
        try:
            params, saved, step = loop.restore_selected(run_dir, int(step))
            return params, _config.from_saved(saved), step
        except loop.TrainingError:
            pass  # no longer kept (or an adopted cell): the export
    params, cfg = policy.load(run_dir / "policy_best")
    return {"policy": params}, cfg, step


def _dev_samples(
    cfg: Any, num: int, cache_dir: str | None = ""
) -> tuple[Any, dict[str, list[str]]]:
    """The first `num` `synthetic-dev` scenes as a `types.Batch` and their classes
    (the scenes from `dev_scenarios`' cache in `cache_dir`)."""
    import jax  # noqa: PLC0415

    from carplan_jax import data  # noqa: PLC0415
    from carplan_jax.evaluation import dev  # noqa: PLC0415
    from waymax_lite import synthetic  # noqa: PLC0415

    devset = dev.dev_scenarios(cfg, num, cache_dir=cache_dir)
    states = [
        jax.tree.map(lambda x, i=i: np.asarray(x)[i], devset.states) for i in range(num)
    ]
    batch = data.SampleBuilder(cfg.features)(states)
    labels = {
        "layout": [synthetic.scenario_layout(dev.DEV_SPLIT, i) for i in range(num)],
        "intention": [
            evaluation.INTENTION_CLASSES[int(c)] for c in np.asarray(devset.intention)
        ],
    }
    return batch, labels


def _forward(params: Mapping[str, Any], cfg: Any, batch: Any, chunk: int = 32):
    """Scene tokens, router outputs and DispHead predictions (if any) of a batch."""
    import jax  # noqa: PLC0415

    from carplan_jax import policy  # noqa: PLC0415
    from carplan_jax.model import disp_head as _disp_head  # noqa: PLC0415

    mc = cfg.model
    disp_params = params.get("disp_head")

    @jax.jit
    def run(features):
        out, ex = policy.apply_net(params["policy"], features, cfg)
        disp = None
        if disp_params:
            disp = (
                _disp_head.DispHead(mc.dim, mc.num_future).apply(
                    {"params": disp_params}, ex.scene
                )
                * mc.disp_scale
            )
        return ex.scene, out.router_probs, out.router_selected, disp

    n = len(np.asarray(batch.features.ref_mask))
    parts = []
    for lo in range(0, n, chunk):
        f = jax.tree.map(lambda x, lo=lo: x[lo : lo + chunk], batch.features)
        parts.append(jax.device_get(run(f)))
    cat = lambda *xs: None if xs[0] is None else np.concatenate(xs)  # noqa: E731
    return [cat(*(p[i] for p in parts)) for i in range(4)]


def diagnose_cell(
    run_dir: pathlib.Path, batch: Any, labels: Mapping[str, Sequence[str]]
) -> dict[str, Any]:
    """The open-loop diagnosis and per-class AR of one cell (see the module doc)."""
    params, cfg, step = _cell_params(run_dir)
    scene, probs, selected, disp = _forward(params, cfg, batch)
    num_agents = np.asarray(batch.targets.disp_agent).shape[1]
    out: dict[str, Any] = {
        "step": step,
        "probe": probe_displacement(scene, batch.targets, num_agents),
    }
    if disp is not None:
        out["dpe"] = displacement_error(disp, batch.targets, num_agents)
    elif cfg.model.use_dpe:
        out["dpe"] = "no kept training checkpoint (the export has no DispHead)"
    if probs.shape[1]:
        valid = np.asarray(batch.features.ref_mask)
        out["router"] = router_statistics(probs, selected, valid, labels)
    out["per_class"] = {}
    for mode in MODE_NAMES:
        path = run_dir / f"eval_{mode}.json"
        if path.exists():
            out["per_class"][mode] = per_class_ar(json.loads(path.read_text()))
    return out


def diagnose_study(
    study: str | pathlib.Path,
    table: Table | str,
    *,
    scenes: int = 256,
    seeds: Sequence[int] = (0, 1, 2),
    progress: bool = True,
) -> dict[str, Any]:
    """`diagnose_cell` of every trained cell of a study: `{variant: {seed: ...}}`."""
    from carplan_jax import policy  # noqa: PLC0415
    from carplan_jax.studies.ablate import TABLES  # noqa: PLC0415

    table = TABLES[table] if isinstance(table, str) else table
    study = pathlib.Path(study)
    cells = [
        (name, seed, study / slug(name) / f"seed{seed}")
        for name in table.variants
        for seed in seeds
    ]
    cells = [c for c in cells if (c[2] / "policy_best").is_dir()]
    if not cells:
        raise ValueError(f"{study}: no trained cell (<variant>/seed<k>/policy_best)")
    _, cfg = policy.load(cells[0][2] / "policy_best")
    batch, labels = _dev_samples(cfg, scenes)
    out: dict[str, Any] = {"scenes": scenes, "cells": {}}
    for name, seed, run_dir in cells:
        if progress:
            print(f"diagnosing {name}/seed{seed}", flush=True)
        out["cells"].setdefault(name, {})[str(seed)] = diagnose_cell(
            run_dir, batch, labels
        )
    return out


def _mean(xs: Sequence[float]) -> str:
    a = np.asarray([x for x in xs if x is not None and np.isfinite(x)], np.float64)
    if not a.size:
        return "-"
    return f"{a.mean():.2f}" + (f" ± {a.std(ddof=1):.2f}" if a.size > 1 else "")


def diagnosis_markdown(diag: Mapping[str, Any]) -> str:
    """The diagnosis as markdown tables (means ± std over seeds)."""
    cells = diag["cells"]
    lines = [
        "# What DPE and CMD do in the trained models",
        "",
        f"Open-loop parts on the first {diag['scenes']} synthetic-dev scenes at "
        "each cell's selected checkpoint.",
        "",
        "## DPE: displacement error and a linear probe of the encoder's tokens",
        "",
        "| Variant | seeds | DispHead error agents / map [m] | probe R² agents "
        "| probe R² map | probe error agents / map [m] |",
        "|---|---|---|---|---|---|",
    ]

    def get(seeds, *path):
        vals = []
        for c in seeds.values():
            v = c
            for p in path:
                v = v.get(p) if isinstance(v, Mapping) else None
            vals.append(v if isinstance(v, int | float) else None)
        return vals

    for name, seeds in cells.items():
        lines.append(
            f"| {name} | {len(seeds)} "
            f"| {_mean(get(seeds, 'dpe', 'agents', 'error_m'))} / "
            f"{_mean(get(seeds, 'dpe', 'map', 'error_m'))} "
            f"| {_mean(get(seeds, 'probe', 'agents', 'r2'))} "
            f"| {_mean(get(seeds, 'probe', 'map', 'r2'))} "
            f"| {_mean(get(seeds, 'probe', 'agents', 'error_m'))} / "
            f"{_mean(get(seeds, 'probe', 'map', 'error_m'))} |"
        )
    routed = {n: s for n, s in cells.items() if any("router" in c for c in s.values())}
    if routed:
        lines += [
            "",
            "## CMD: the router per MoE layer",
            "",
            "| Variant | layer | dead experts | top-1 share of the busiest expert "
            "| I(expert; layout) / H | I(expert; intention) / H |",
            "|---|---|---|---|---|---|",
        ]
        for name, seeds in routed.items():
            nl = max(len(c.get("router", [])) for c in seeds.values())
            for li in range(nl):
                layer = [
                    c["router"][li]
                    for c in seeds.values()
                    if len(c.get("router", [])) > li
                ]
                lines.append(
                    f"| {name} | {li + 1} "
                    f"| {_mean([x['dead'] for x in layer])} "
                    f"| {_mean([x['top1_share'] for x in layer])} "
                    f"| {_mean([x['info/layout'] for x in layer])} "
                    f"| {_mean([x['info/intention'] for x in layer])} |"
                )
    for mode, title in MODE_NAMES.items():
        per = {
            n: [c["per_class"][mode] for c in s.values() if mode in c["per_class"]]
            for n, s in cells.items()
        }
        per = {n: v for n, v in per.items() if v}
        if not per:
            continue
        for kind in ("layout", "intention"):
            classes = list(
                dict.fromkeys(k for v in per.values() for x in v for k in x[kind])
            )
            counts = {
                k: next(
                    x[kind][k]["n"] for v in per.values() for x in v if k in x[kind]
                )
                for k in classes
            }
            lines += [
                "",
                f"## Closed-loop AR[95:75] by {kind} ({title})",
                "",
                "| Variant | "
                + " | ".join(f"{k} ({counts[k]})" for k in classes)
                + " |",
                "|---|" + "---|" * len(classes),
            ]
            for name, v in per.items():
                row = [
                    _mean([x[kind].get(k, {}).get("AR") for x in v]) for k in classes
                ]
                lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carplan_jax.studies.diagnose", description=__doc__
    )
    ap.add_argument("--study", required=True, help="a `carplan ablate` workdir")
    ap.add_argument("--table", default="A")
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default=None, help="default: the study directory")
    args = ap.parse_args(argv)
    diag = diagnose_study(
        args.study,
        args.table,
        scenes=args.scenes,
        seeds=[int(s) for s in args.seeds.split(",") if s],
    )
    out = pathlib.Path(args.out or args.study)
    out.mkdir(parents=True, exist_ok=True)
    (out / "diagnosis.json").write_text(json.dumps(diag, indent=1, default=float))
    md = diagnosis_markdown(diag)
    (out / "diagnosis.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
