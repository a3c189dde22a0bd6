"""Adopting a finished `carplan train` run as one cell of an ablation study.

A run trained before with exactly a cell's config (an exported run:
`config.json`, `params/`, its `train_log.jsonl`) can stand in for that cell
instead of being trained again; any config difference is an error naming the
keys.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence
from typing import Any

__all__ = ["adopt_run", "write_json"]


def write_json(path: pathlib.Path, obj: Any) -> None:
    """Writes `obj` as JSON atomically: a killed study never leaves half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    tmp.replace(path)


def adopt_run(
    source: str | pathlib.Path,
    run_dir: str | pathlib.Path,
    cfg: Any,
    overrides: Sequence[str] = (),
) -> dict[str, Any]:
    """Makes an exported run the finished training of one study cell.

    The run must have been trained with exactly the cell's config: its saved
    `config.json` is compared key by key with `cfg` (the model, the data, the
    schedule, the seed, everything; a key the config gained since the run
    counts with its default). The source is not modified: its policy is
    copied to `run_dir/policy_best`, its log to `run_dir/log.jsonl`, and
    `train_summary.json` records where it came from.

    Args:
      source: an exported run: `config.json`, `params/` (optionally
        `predictor/`) and the run's log as `train_log.jsonl` or `log.jsonl`,
        whose `done` event names the selected step.
      run_dir: the cell's directory (`workdir/<variant>/seed<k>`).
      cfg: the cell's config.
      overrides: the cell's overrides (recorded).

    Returns:
      The written train summary.

    Raises:
      ValueError: the source lacks a file, or its config differs from `cfg`.
    """
    import shutil  # noqa: PLC0415

    from carplan_jax import config as _config  # noqa: PLC0415

    source = pathlib.Path(source).absolute()
    run_dir = pathlib.Path(run_dir)
    logs = [p for p in (source / "train_log.jsonl", source / "log.jsonl") if p.exists()]
    for need, ok in (
        ("config.json", (source / "config.json").exists()),
        ("params/", (source / "params").is_dir()),
        ("train_log.jsonl", bool(logs)),
    ):
        if not ok:
            raise ValueError(f"cannot adopt {source}: no {need}")
    saved = json.loads((source / "config.json").read_text())
    # Keys added to the config since the run was trained take their defaults
    # (what that code did), as when the run is loaded.
    try:
        saved = _config.to_dict(_config.from_dict(saved, type(cfg)))
    except (TypeError, ValueError) as err:
        raise ValueError(f"cannot adopt {source}: its config.json: {err}") from err
    # The preset's name is a label (a renamed preset version trains the same).
    saved["name"] = cfg.name
    diffs = _config.differences(saved, _config.to_dict(cfg))
    if diffs:
        lines = "\n".join(f"  {k}: run {a!r} != cell {b!r}" for k, a, b in diffs)
        raise ValueError(
            f"cannot adopt {source}: it was trained with another config:\n{lines}"
        )
    events = [json.loads(x) for x in logs[0].read_text().splitlines() if x.strip()]
    done = [e for e in events if e.get("event") == "done"]
    if not done or "selected_step" not in done[-1]:
        raise ValueError(
            f"cannot adopt {source}: {logs[0].name} has no 'done' event with "
            "the selected step (an unfinished run)"
        )
    # Wall time from the log's per-interval rates (an interval holds its steps
    # and any validation run in it; start-up is not counted).
    prev, step_s = 0, 0.0
    for e in events:
        if e.get("event") == "train" and e.get("steps_per_s"):
            step_s += (e["step"] - prev) / e["steps_per_s"]
            prev = e["step"]
    if run_dir.exists():
        raise ValueError(
            f"cannot adopt {source}: {run_dir} exists already (a run trained there?)"
        )
    tmp = run_dir.with_name(run_dir.name + ".adopting")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(
        source,
        tmp / "policy_best",
        # Not the log (copied below) nor a `carplan eval` output kept beside it.
        ignore=shutil.ignore_patterns("*.jsonl", "COMMAND", "eval"),
    )
    shutil.copyfile(logs[0], tmp / "log.jsonl")
    summary = {
        "step": int(done[-1]["step"]),
        "selected_step": int(done[-1]["selected_step"]),
        "wall_s": step_s,
        "wall_s_source": "summed from the adopted log's per-interval rates",
        "adopted_from": str(source),
        "overrides": list(overrides),
    }
    write_json(tmp / "train_summary.json", summary)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp.replace(run_dir)
    return summary
