"""One trained run's closed-loop evaluation in a study's agents modes.

Every study (the ablation, the fine-tuning comparison) evaluates the policy a
run selected (`<run>/policy_best`) the same way: one results file per agents
mode, `<run>/eval_<key>.json` (`waymax_lite.results` schema, per-scenario
values), `key` being the agents mode (`idm` reactive, `log` non-reactive) with
`_pp` when the hybrid rule-based post-processing runs at its defaults (the
policy is loaded without its prediction head, so the post-processing forecasts
the other agents at constant velocity; `carplan eval --post-process` uses the
head's forecasts where the export has one). A file that exists is never
recomputed, so a killed study resumes.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from carplan_jax.studies.adopt import write_json
from carplan_jax.studies.tables import OPEN_LOOP_KEYS

__all__ = [
    "POST_PROCESS_CHOICES",
    "eval_modes",
    "evaluate_run",
    "lazy_scenarios",
    "post_process_note",
    "selected_open_loop",
]

POST_PROCESS_CHOICES = ("off", "on", "both")


def eval_modes(agents: Sequence[str], post_process: str) -> list[tuple[str, str, bool]]:
    """`[(file key, agents mode, post-processed), ...]` of a study's settings."""
    if post_process not in POST_PROCESS_CHOICES:
        raise ValueError(
            f"post_process={post_process!r}; choose from {POST_PROCESS_CHOICES}"
        )
    pps = {"off": (False,), "on": (True,), "both": (False, True)}[post_process]
    return [(mode + ("_pp" if pp else ""), mode, pp) for mode in agents for pp in pps]


def post_process_note(post_process: str) -> str:
    """How a study's tables were post-processed (a line of their header)."""
    rules = (
        "the hybrid rule-based selection at its defaults, other agents forecast "
        "at constant velocity"
    )
    return {
        "off": "none",
        "on": f"every table: {rules}",
        "both": f"the `_pp` tables: {rules}",
    }[post_process]


def lazy_scenarios(data: str, num: int | None) -> Callable[[], list]:
    """`scenarios()` for `evaluate_run`: the scenes of `data` (first `num`),
    loaded on the first call and kept for every run of the study."""
    scenes: list = []

    def scenarios() -> list:
        if not scenes:
            from waymax_lite import cli as wl_cli  # noqa: PLC0415

            scenes.extend(wl_cli.iter_scenarios(data, num))
        return scenes

    return scenarios


def evaluate_run(
    run_dir: str | pathlib.Path,
    modes: Sequence[tuple[str, str, bool]],
    scenarios: Callable[[], list],
    *,
    name: str,
    data: str,
    num: int | None,
    batch_size: int = 16,
    progress: bool = True,
    description: str | None = None,
    command: str = "carplan ablate",
    meta: Mapping[str, Any] | None = None,
    report_only: bool = False,
) -> dict[str, dict[str, Any]]:
    """`{key: results payload}` of `run_dir/policy_best` in every mode of `modes`.

    Args:
      run_dir: a run with `policy_best/` (its dev-selected policy export).
      modes: `eval_modes(...)` output.
      scenarios: returns the scenes (called once, only when something is
        evaluated; the caller caches it across runs).
      name: the run's name in the results files.
      data, num: what `scenarios` holds (recorded in the files).
      batch_size: closed-loop evaluation batch.
      progress: progress bars.
      description: the progress bars' prefix (default `name`).
      command, meta: recorded in the files.
      report_only: read what exists, evaluate nothing.
    """
    from carplan_jax import evaluation as carplan_evaluation  # noqa: PLC0415
    from carplan_jax.evaluation import postprocess  # noqa: PLC0415
    from waymax_lite import results  # noqa: PLC0415

    run_dir = pathlib.Path(run_dir)
    out: dict[str, dict[str, Any]] = {}
    loaded = None
    for key, mode, pp in modes:
        eval_file = run_dir / f"eval_{key}.json"
        if not eval_file.exists():
            if report_only:
                continue
            if loaded is None:
                loaded = carplan_evaluation.load_checkpoint(run_dir / "policy_best")
            params, ecfg = loaded
            scenes = scenarios()
            res = carplan_evaluation.evaluate_carplan(
                params,
                ecfg,
                scenes,
                agents=mode,
                batch_size=batch_size,
                progress=progress,
                total=len(scenes),
                description=f"{description or name}/{key}",
                post_process=postprocess.PostProcessConfig() if pp else None,
            )
            payload = results.results_payload(
                [results.run_record(name, mode, res)],
                command=command,
                data=data,
                num=num,
                meta={**(meta or {}), "post_process": pp},
            )
            write_json(eval_file, payload)
        out[key] = json.loads(eval_file.read_text())
    return out


def selected_open_loop(
    run_dir: str | pathlib.Path, summary: Mapping[str, Any] | None = None
) -> dict[str, float]:
    """Open-loop validation metrics of a run's selected checkpoint (logged at its
    step; without a summary, the step its dev curve selects), else the run's
    last validation."""
    from carplan_jax.studies import curves  # noqa: PLC0415
    from carplan_jax.training import loop as train  # noqa: PLC0415

    run_dir = pathlib.Path(run_dir)
    summary = dict(summary or {})
    step = summary.get("selected_step")
    if step is None:
        try:
            step = curves.best_step(curves.dev_curve(run_dir))
        except FileNotFoundError:
            return {}
    entry = train.logged_validation(run_dir, step)
    found = {k: entry[k] for k in OPEN_LOOP_KEYS if k in entry}
    if not found:
        val = summary.get("val") or {}
        found = {k: val[k] for k in OPEN_LOOP_KEYS if k in val}
    return found
