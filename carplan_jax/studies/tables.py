"""An ablation's results as a table: seed mean +- std and paired bootstrap CIs.

`summarize` turns every cell's closed-loop results (per-scenario values) into
per-variant means over seeds and, against the reference variant, 95 % paired
bootstrap intervals over scenes with the seeds resampled; `table_markdown`
renders them with a verdict per variant.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from waymax_lite import evaluation, nuplan, results
from waymax_lite.compare import paired_bootstrap


class Table:
    """One ablation table: named variants (config overrides) and the reference."""

    def __init__(
        self, title: str, reference: str, variants: Mapping[str, Sequence[str]]
    ):
        if reference not in variants:
            raise ValueError(f"reference {reference!r} is not a variant")
        self.title = title
        self.reference = reference
        self.variants = {k: tuple(v) for k, v in variants.items()}


# Per-episode values (one per scene) with a paired interval; x100 like the table.
PAIRED_KEYS = (evaluation.AR_MEAN_KEY, "OR", "CR", "PR", nuplan.CLS_KEY)
SUMMARY_KEYS = (evaluation.MAR_KEY, *PAIRED_KEYS)
OPEN_LOOP_KEYS = ("val/ade", "val/fde")
# The tables' agents modes (`_pp`: with the hybrid post-processing).
MODE_NAMES = {
    "idm": "reactive",
    "log": "non-reactive",
    "idm_pp": "reactive, with post-processing",
    "log_pp": "non-reactive, with post-processing",
}


def slug(name: str) -> str:
    """A variant name as a folder name (`+DPE` -> `plus_dpe`)."""
    keep = [c if c.isalnum() else "_" for c in name.replace("+", "plus_")]
    return "".join(keep).strip("_").lower() or "variant"


def _per_scene(payload: Mapping[str, Any], key: str) -> tuple[list[str], np.ndarray]:
    run = payload["runs"][0]
    ps = run["per_scenario"]
    return list(ps[results.SCENARIO_ID_KEY]), np.asarray(ps[key], np.float64)


def _mean_std(xs: Sequence[float]) -> dict[str, float]:
    a = np.asarray([x for x in xs if x is not None], np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    std = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return {"mean": float(a.mean()), "std": std, "n": int(a.size)}


def summarize(
    runs: Mapping[str, Mapping[int, Mapping[str, Any]]],
    reference: str,
    *,
    costs: Mapping[str, Mapping[str, Any]] | None = None,
    num_samples: int = 2000,
) -> dict[str, Any]:
    """Seed statistics and paired differences per variant and agents mode.

    Args:
      runs: `variant -> seed -> record`, a record holding `eval` (agents mode ->
        results payload of that run) and `open_loop` (metric -> value).
      reference: the variant differences are taken against.
      costs: `variant -> cost.policy_cost` output (optional).
      num_samples: bootstrap draws.

    Returns:
      `{'modes': {mode: {variant: {'seeds', key: mean/std, 'delta': {key: ...}}}},
      'open_loop': {variant: {key: mean/std}}, 'cost': {variant: dict}}`.

    Raises:
      ValueError: when the reference is missing or runs disagree on the scenes.
    """
    if reference not in runs:
        raise ValueError(f"reference variant {reference!r} has no runs")
    modes = sorted(
        {m for seeds in runs.values() for r in seeds.values() for m in r["eval"]}
    )
    out: dict[str, Any] = {"modes": {}, "open_loop": {}, "cost": {}}
    for mode in modes:
        table: dict[str, Any] = {}
        ref_vals: dict[str, np.ndarray] = {}
        ref_ids: list[str] | None = None
        for variant in [reference, *[v for v in runs if v != reference]]:
            seeds = sorted(s for s, r in runs[variant].items() if mode in r["eval"])
            if not seeds:
                continue
            payloads = [runs[variant][s]["eval"][mode] for s in seeds]
            row: dict[str, Any] = {"seeds": seeds}
            for key in SUMMARY_KEYS:
                row[key] = _mean_std(
                    [p["runs"][0]["summary"].get(key) for p in payloads]
                )
            per_key: dict[str, np.ndarray] = {}
            for key in PAIRED_KEYS:
                rows, ids = [], None
                for p in payloads:
                    sid, vals = _per_scene(p, key)
                    if ids is not None and sid != ids:
                        raise ValueError(
                            f"{variant}: seeds were evaluated on other scenes"
                        )
                    ids = sid
                    rows.append(vals)
                per_key[key] = 100.0 * np.stack(rows)
                if variant == reference:
                    ref_ids = ids
                elif ids != ref_ids:
                    raise ValueError(
                        f"{variant} and {reference} were evaluated on other scenes"
                    )
            if variant == reference:
                ref_vals = per_key
            else:
                row["delta"] = {
                    key: paired_bootstrap(
                        per_key[key], ref_vals[key], num_samples=num_samples
                    )
                    for key in PAIRED_KEYS
                }
            table[variant] = row
        out["modes"][mode] = table
    for variant, seeds in runs.items():
        out["open_loop"][variant] = {
            key: _mean_std([r.get("open_loop", {}).get(key) for r in seeds.values()])
            for key in OPEN_LOOP_KEYS
        }
        if costs and variant in costs:
            out["cost"][variant] = dict(costs[variant])
    return out


def _ms(stat: Mapping[str, float], digits: int = 2) -> str:
    if not stat or stat.get("n", 0) == 0:
        return "-"
    if stat["n"] == 1:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _num(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _delta(d: Mapping[str, float] | None) -> str:
    if not d:
        return "ref."
    return f"{d['diff']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}]"


def _verdict(name: str, reference: str, delta: Mapping[str, Any], mode: str) -> str:
    ar, off, col = delta[evaluation.AR_MEAN_KEY], delta["OR"], delta["CR"]

    def word(d, higher_is_better=True):
        if d["lo"] > 0:
            return "better" if higher_is_better else "worse"
        if d["hi"] < 0:
            return "worse" if higher_is_better else "better"
        return "no clear difference"

    return (
        f"- {name} vs {reference} ({mode}): AR[95:75] {_delta(ar)} -> {word(ar)}; "
        f"OR {_delta(off)} -> {word(off, False)}; "
        f"CR {_delta(col)} -> {word(col, False)}"
    )


def table_markdown(
    summary: Mapping[str, Any],
    table: Table,
    meta: Mapping[str, Any],
    *,
    kind: str = "Ablation",
) -> str:
    """The study as markdown: one table per agents mode, then the verdicts."""
    lines = [f"# {kind}: {table.title}", ""]
    for key, value in meta.items():
        lines.append(f"- {key}: {value}")
    lines.append("")
    mode_names = MODE_NAMES
    verdicts: list[str] = []
    for mode, rows in summary["modes"].items():
        lines += [
            f"## {mode_names.get(mode, mode)} (mean ± std over seeds; Δ vs "
            f"{table.reference}: difference [95 % paired bootstrap CI])",
            "",
            "| Variant | seeds | AR[95:75] | ΔAR[95:75] | mAR[95:75] | OR | ΔOR "
            "| CR | ΔCR | PR | CLS | ADE | FDE | params | GFLOPs | plans/s (B=1) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for variant, row in rows.items():
            delta = row.get("delta")
            ol = summary["open_loop"].get(variant, {})
            c = summary["cost"].get(variant, {})
            lines.append(
                "| "
                + " | ".join(
                    [
                        variant,
                        str(len(row["seeds"])),
                        _ms(row[evaluation.AR_MEAN_KEY]),
                        _delta(delta and delta[evaluation.AR_MEAN_KEY]),
                        _ms(row[evaluation.MAR_KEY]),
                        _ms(row["OR"]),
                        _delta(delta and delta["OR"]),
                        _ms(row["CR"]),
                        _delta(delta and delta["CR"]),
                        _ms(row["PR"]),
                        _ms(row[nuplan.CLS_KEY]),
                        _ms(ol.get("val/ade", {})),
                        _ms(ol.get("val/fde", {})),
                        f"{c['policy_params'] / 1e6:.3f} M" if c else "-",
                        _num(c.get("gflops_per_plan"), 4),
                        _num(c.get("plans_per_s_b1"), 1),
                    ]
                )
                + " |"
            )
            if delta:
                verdicts.append(
                    _verdict(
                        variant, table.reference, delta, mode_names.get(mode, mode)
                    )
                )
        lines.append("")
    if verdicts:
        lines += [
            "## Verdicts (a difference counts only when its 95 % interval excludes 0)",
            "",
            *verdicts,
            "",
        ]
    return "\n".join(lines)
