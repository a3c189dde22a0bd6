"""Closed-loop dev learning curves of training runs: a table and a picture.

    python -m carplan_jax.studies.curves NAME=RUN_OR_LOG [NAME=...] --out PREFIX

Each `RUN_OR_LOG` is a `carplan train` workdir (its `log.jsonl`), an export
with its `train_log.jsonl`, or a log file. Writes `PREFIX.md` (dev AR[95:75] /
OR / CR and open-loop ADE at every validated step, the best step marked) and
`PREFIX.png` (dev AR[95:75] against the step, one line per run).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["best_step", "dev_curve", "curves_markdown", "plot_curves", "main"]

DEV_KEYS = ("dev/AR[95:75]", "dev/OR", "dev/CR")
SELECT_KEY = "dev/select"


def _log_path(path: str | pathlib.Path) -> pathlib.Path:
    path = pathlib.Path(path)
    for name in ("log.jsonl", "train_log.jsonl"):
        if (path / name).is_file():
            return path / name
    if path.is_file():
        return path
    raise FileNotFoundError(f"{path}: no log.jsonl or train_log.jsonl")


def dev_curve(path: str | pathlib.Path) -> list[dict[str, Any]]:
    """`[{'step', 'dev/AR[95:75]', 'dev/OR', 'dev/CR', 'val/ade'}, ...]` by step.

    Every logged closed-loop validation of the run; a step validated twice (a
    resumed run) keeps its last entry.
    """
    rows: dict[int, dict[str, Any]] = {}
    for line in _log_path(path).read_text().splitlines():
        if not line.strip():
            continue
        entry = json.loads(line)
        if DEV_KEYS[0] not in entry:
            continue
        row = {"step": int(entry["step"])}
        for key in (*DEV_KEYS, SELECT_KEY, "val/ade"):
            value = entry.get(key)
            row[key] = None if value is None else float(value)
        rows[row["step"]] = row
    return [rows[s] for s in sorted(rows)]


def best_step(curve: Sequence[Mapping[str, Any]]) -> int | None:
    """The step training's selection picks (highest dev/select, else AR)."""
    scored = [
        (r[SELECT_KEY] if r[SELECT_KEY] is not None else r[DEV_KEYS[0]], -r["step"])
        for r in curve
    ]
    return -max(scored)[1] if scored else None


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.{digits}f}"


def curves_markdown(curves: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """One table: a row per validated step, AR / OR / CR / ADE per run."""
    steps = sorted({r["step"] for c in curves.values() for r in c})
    best = {name: best_step(c) for name, c in curves.items()}
    head = ["step"] + [f"{n}: AR[95:75] / OR / CR / ADE" for n in curves]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for step in steps:
        cells = [str(step)]
        for name, curve in curves.items():
            row = next((r for r in curve if r["step"] == step), None)
            if row is None:
                cells.append("")
                continue
            text = " / ".join([_fmt(row[k]) for k in DEV_KEYS] + [_fmt(row["val/ade"])])
            cells.append(f"**{text}** (selected)" if best[name] == step else text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(
    curves: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | pathlib.Path,
    levels: Mapping[str, float] | None = None,
) -> None:
    """Dev AR[95:75] against the step, one line per run (PNG); `levels` are
    dashed horizontal lines (`label -> dev AR[95:75]`, e.g. the run a
    fine-tuning started from)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    for name, curve in curves.items():
        steps = [r["step"] for r in curve]
        ax.plot(steps, [r[DEV_KEYS[0]] for r in curve], marker="o", label=name)
    for label, value in (levels or {}).items():
        ax.axhline(value, color="grey", ls="--", lw=1, label=label)
    ax.set_xlabel("training step")
    ax.set_ylabel("dev AR[95:75] (closed loop)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=RUN_DIR_OR_LOG")
    parser.add_argument("--out", required=True, help="writes OUT.md and OUT.png")
    args = parser.parse_args(argv)
    curves = {}
    for item in args.runs:
        name, sep, path = item.partition("=")
        if not sep:
            parser.error(f"{item!r} is not NAME=PATH")
        curves[name] = dev_curve(path)
        if not curves[name]:
            parser.error(f"{path}: no closed-loop validation logged")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(curves_markdown(curves))
    plot_curves(curves, out.with_suffix(".png"))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
