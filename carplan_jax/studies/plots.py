"""Pictures of a study: a forest plot of the differences, the cells' dev curves.

`forest_plot` draws, per variant, its paired difference to the reference
variant (mean over seeds) with the 95 % bootstrap interval, one panel per
metric; `study_curves_plot` draws every cell's closed-loop dev AR[95:75]
against the training step, one panel per variant and one line per seed.
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

from carplan_jax.studies import curves as _curves

__all__ = ["FOREST_KEYS", "forest_plot", "study_curves_plot"]

FOREST_KEYS = ("AR[95:75]", "OR", "CR")


def _pyplot():
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def forest_plot(
    summary: Mapping[str, Any],
    mode: str,
    path: str | pathlib.Path,
    keys: Sequence[str] = FOREST_KEYS,
    title: str = "",
) -> list[str]:
    """Each variant's difference to the reference with its interval (PNG).

    Args:
      summary: `tables.summarize` output.
      mode: the agents mode (`'idm'`, `'log'`).
      path: the PNG to write.
      keys: metrics, one panel each (x100 values, as in the table).
      title: the figure's title.

    Returns:
      The variants drawn (top to bottom); the reference has no row.
    """
    table = summary["modes"][mode]
    names = [v for v, row in table.items() if row.get("delta")]
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(keys), figsize=(3.2 * len(keys), 0.6 * len(names) + 1.4), dpi=120
    )
    axes = [axes] if len(keys) == 1 else list(axes)
    ys = list(range(len(names)))[::-1]
    for ax, key in zip(axes, keys, strict=True):
        for y, name in zip(ys, names, strict=True):
            d = table[name]["delta"][key]
            ax.errorbar(
                d["diff"],
                y,
                xerr=[[d["diff"] - d["lo"]], [d["hi"] - d["diff"]]],
                fmt="o",
                capsize=4,
                color="tab:blue",
            )
        ax.axvline(0.0, color="grey", lw=1, ls="--")
        ax.set_yticks(ys, names if ax is axes[0] else [""] * len(names))
        ax.set_ylim(-0.7, len(names) - 0.3)
        ax.set_xlabel(f"Δ{key} vs {_reference(table)}")
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return names


def _reference(table: Mapping[str, Any]) -> str:
    refs = [v for v, row in table.items() if not row.get("delta")]
    return refs[0] if refs else "reference"


def study_curves_plot(
    cells: Mapping[str, Mapping[int, str | pathlib.Path]],
    path: str | pathlib.Path,
    title: str = "",
) -> dict[str, dict[int, int]]:
    """Dev AR[95:75] against the step: a panel per variant, a line per seed.

    Args:
      cells: `variant -> seed -> run directory` (cells without a logged
        closed-loop validation are left out).
      path: the PNG to write.
      title: the figure's title.

    Returns:
      `variant -> seed -> number of validations drawn`.
    """
    drawn: dict[str, dict[int, int]] = {}
    loaded = {}
    for variant, seeds in cells.items():
        for seed, run in sorted(seeds.items()):
            try:
                curve = _curves.dev_curve(run)
            except FileNotFoundError:
                continue
            if curve:
                loaded.setdefault(variant, {})[seed] = curve
                drawn.setdefault(variant, {})[seed] = len(curve)
    plt = _pyplot()
    n = max(len(loaded), 1)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), dpi=120, sharey=True)
    axes = [axes] if n == 1 else list(axes)
    for ax, (variant, seeds) in zip(axes, loaded.items(), strict=False):
        for seed, curve in seeds.items():
            ax.plot(
                [r["step"] for r in curve],
                [r[_curves.DEV_KEYS[0]] for r in curve],
                marker="o",
                ms=3,
                label=f"seed {seed}",
            )
        ax.set_title(variant, fontsize=10)
        ax.set_xlabel("training step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("dev AR[95:75]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return drawn
