"""Paired comparison of two evaluations on the same scenes (results files).

Two policies evaluated on the same scenarios differ per scene; the scene-to-scene
spread is shared by both, so the difference of their means is far better
determined than the two means are. `paired_bootstrap` resamples the scenes once
for both arms (and, with several training seeds per arm, each arm's seeds too);
`compare_results` pairs the runs of two results files (`waymax_lite.results`
schema) by agents mode and scenario id:

    waymax-lite compare NEW.json REF.json [--run NAME] [--ref-run NAME]

prints, per pair of runs, `new - reference` with a 95 % interval for AR[95:75],
OR, CR, PR and the CLS (values x100, as in the tables).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from waymax_lite import evaluation, results

__all__ = [
    "COMPARE_KEYS",
    "compare_markdown",
    "compare_results",
    "paired_bootstrap",
    "paired_runs",
]

# Per-episode values (fractions in the files, x100 in every table).
COMPARE_KEYS = (evaluation.AR_MEAN_KEY, "OR", "CR", "PR", "CLS")


def paired_bootstrap(
    values: np.ndarray,
    reference: np.ndarray,
    *,
    num_samples: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float]:
    """Difference of means `values - reference` with a paired bootstrap interval.

    Each bootstrap draw resamples the scenes (the same draw for both: paired) and,
    independently per arm, the seeds; the statistic is the difference of the
    seed-averaged scene means. With one seed per arm it is the plain paired
    bootstrap over scenes.

    Args:
      values, reference: `(S, N)` per-seed, per-scene values over the same N
        scenes in the same order (S may differ between the two); `(N,)` is one
        seed.
      num_samples: bootstrap draws.
      seed: numpy seed of the draws (the interval is deterministic).
      level: coverage of the percentile interval.

    Returns:
      `{'diff', 'lo', 'hi'}` in the units of the inputs.
    """
    v = np.atleast_2d(np.asarray(values, np.float64))
    r = np.atleast_2d(np.asarray(reference, np.float64))
    if v.shape[1] != r.shape[1]:
        raise ValueError(f"scene counts differ: {v.shape[1]} vs {r.shape[1]}")
    n = v.shape[1]
    rng = np.random.default_rng(seed)

    def seed_weights(s: int) -> np.ndarray:
        if s == 1:
            return np.ones((num_samples, 1))
        return rng.multinomial(s, np.full(s, 1.0 / s), size=num_samples) / s

    per_scene = seed_weights(v.shape[0]) @ v - seed_weights(r.shape[0]) @ r
    idx = rng.integers(0, n, size=(num_samples, n))
    draws = np.take_along_axis(per_scene, idx, axis=1).mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(draws, [alpha, 1.0 - alpha])
    return {
        "diff": float(v.mean(0).mean() - r.mean(0).mean()),
        "lo": float(lo),
        "hi": float(hi),
    }


def paired_runs(
    new: Mapping[str, Any],
    reference: Mapping[str, Any],
    *,
    run: str | None = None,
    ref_run: str | None = None,
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """The `(new record, reference record)` pairs two results payloads compare.

    A pair has the same agents mode; without names, also the same run name (a
    policy evaluated twice, e.g. two checkpoints with one label). `run` /
    `ref_run` pick the run names on either side (e.g. `baseline` against
    `CarPLAN`).
    """
    pairs = []
    for a in new["runs"]:
        if run is not None and a["name"] != run:
            continue
        for b in reference["runs"]:
            if b["agents"] != a["agents"]:
                continue
            if b["name"] != (ref_run if ref_run is not None else a["name"]):
                continue
            pairs.append((a, b))
    return pairs


def _scene_order(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[int]:
    """Indices that put `a`'s per-scene values in `b`'s scenario order.

    Raises:
      ValueError: the two records cover other scenes.
    """
    ids_a = [str(s) for s in a["per_scenario"][results.SCENARIO_ID_KEY]]
    ids_b = [str(s) for s in b["per_scenario"][results.SCENARIO_ID_KEY]]
    if sorted(ids_a) != sorted(ids_b):
        only_a, only_b = set(ids_a) - set(ids_b), set(ids_b) - set(ids_a)
        raise ValueError(
            f"{a['label']} and {b['label']} cover other scenes ({len(ids_a)} vs "
            f"{len(ids_b)}; {len(only_a)} only in the first, {len(only_b)} only in "
            f"the second, e.g. {sorted(only_a or only_b)[:3]}): a paired "
            "comparison needs the same scenarios"
        )
    where = {s: i for i, s in enumerate(ids_a)}
    return [where[s] for s in ids_b]


def compare_results(
    new: Mapping[str, Any],
    reference: Mapping[str, Any],
    *,
    run: str | None = None,
    ref_run: str | None = None,
    keys: Sequence[str] = COMPARE_KEYS,
    num_samples: int = 2000,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Paired differences `new - reference` of every run pair (see `paired_runs`).

    Args:
      new, reference: results payloads (`results.read_results`).
      run, ref_run: run names on either side (default: equal names).
      keys: per-scenario values compared (a key either file lacks is skipped).
      num_samples, seed: bootstrap draws and their numpy seed.

    Returns:
      One dict per pair: `new`, `reference` (labels), `agents`, `scenes`, and
      `deltas`: `{key: {'diff', 'lo', 'hi', 'new', 'reference'}}` x100.

    Raises:
      ValueError: no run pairs, or a pair whose scenario sets differ.
    """
    pairs = paired_runs(new, reference, run=run, ref_run=ref_run)
    if not pairs:
        names = lambda p: sorted({r["name"] for r in p["runs"]})  # noqa: E731
        raise ValueError(
            f"no runs to pair (run={run!r}, ref_run={ref_run!r}); the new file has "
            f"runs {names(new)}, the reference {names(reference)} (pass these names; "
            "each is paired per agents mode)"
        )
    out = []
    for a, b in pairs:
        order = _scene_order(a, b)
        pa, pb = a["per_scenario"], b["per_scenario"]
        deltas: dict[str, dict[str, float]] = {}
        for key in keys:
            if key not in pa or key not in pb:
                continue
            va = 100.0 * np.asarray(pa[key], np.float64)[order]
            vb = 100.0 * np.asarray(pb[key], np.float64)
            d = paired_bootstrap(va, vb, num_samples=num_samples, seed=seed)
            deltas[key] = {**d, "new": float(va.mean()), "reference": float(vb.mean())}
        out.append(
            {
                "new": a["label"],
                "reference": b["label"],
                "agents": a["agents"],
                "scenes": len(order),
                "deltas": deltas,
            }
        )
    return out


def _cell(d: Mapping[str, float] | None) -> str:
    if not d:
        return "-"
    return f"{d['diff']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}]"


def compare_markdown(
    rows: Sequence[Mapping[str, Any]], keys: Sequence[str] = COMPARE_KEYS
) -> str:
    """The `compare_results` rows as a markdown table (new - reference [95 % CI])."""
    head = ["new", "reference", "scenes", *(f"Δ{k}" for k in keys)]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        cells = [r["new"], r["reference"], str(r["scenes"])]
        cells += [_cell(r["deltas"].get(k)) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return (
        "\n".join(lines)
        + "\n\nnew - reference, x100, with a 95 % paired bootstrap interval over "
        "the scenes; a difference is clear when its interval excludes 0.\n"
    )
