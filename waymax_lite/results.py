"""The results files of `waymax-lite eval` and `carplan eval` (one schema).

Both commands build one record per evaluation run with `run_record`, wrap the
records with `results_payload` and write them with `write_results`: a JSON file
(`SCHEMA`) and, next to it, a markdown table (`results_markdown`). Everything in
`EvalResult.episodes` (any `(N,)` array) lands in the record's `per_scenario`
and everything in `EvalResult.summary` in its `summary`, so new per-episode
terms need no change here; list new summary keys in `extra_columns` to put them
in the table.

  {"schema": "waymax_lite.results/v1", "command": "carplan eval",
   "data": "synthetic-val", "num": 200, "compat": "latentdriver", "meta": {...},
   "runs": [{"name": "stationary", "label": "stationary (reactive)",
             "agents": "idm", "protocol": {...}, "summary": {...},
             "num_scenarios": 200, "seconds": 3.1, "scenario_steps_per_s": 5161.3,
             "per_scenario": {"scenario_id": [...], "OR": [...], ...},
             "extra": {}}, ...]}

`read_results` also reads the two older layouts (a bare list of `carplan eval`
records, and `waymax-lite eval`'s `{"data", "num", "compat", "runs": [{"policy",
..., "scenario_ids"}]}`) and returns them in this schema.
"""

from __future__ import annotations

import json
import math
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from waymax_lite import evaluation

if TYPE_CHECKING:
    from waymax_lite import runner

SCHEMA = "waymax_lite.results/v1"
TOP_LEVEL_KEYS = ("schema", "command", "data", "num", "compat", "meta", "runs")
RECORD_KEYS = (
    "name",
    "label",
    "agents",
    "protocol",
    "summary",
    "num_scenarios",
    "seconds",
    "scenario_steps_per_s",
    "per_scenario",
    "extra",
)
SCENARIO_ID_KEY = "scenario_id"


def run_label(name: str, agents: str) -> str:
    """The table row name of a run, e.g. `log (reactive)` for `agents="idm"`."""
    return f"{name} ({'reactive' if agents == 'idm' else 'non-reactive'})"


def run_record(
    name: str,
    agents: str,
    result: runner.EvalResult,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-friendly record of one evaluation run (`RECORD_KEYS`).

    Args:
      name: the policy / model name (`log`, `CarPLAN`, ...).
      agents: the sim agents' mode of the run (`idm` or `log`).
      result: what `runner.evaluate_policy` returned.
      extra: command-specific additions (e.g. `carplan eval`'s `failures`).
    """
    per_scenario = {SCENARIO_ID_KEY: list(result.scenario_ids)}
    for key, value in result.episodes.items():
        per_scenario[str(key)] = evaluation.to_json(np.asarray(value))
    return {
        "name": name,
        "label": run_label(name, agents),
        "agents": agents,
        "protocol": evaluation.to_json(dict(result.protocol)),
        "summary": evaluation.to_json(result.summary),
        "num_scenarios": len(result.scenario_ids),
        "seconds": round(float(result.seconds), 3),
        "scenario_steps_per_s": round(
            result.scenario_steps / max(float(result.seconds), 1e-9), 1
        ),
        "per_scenario": per_scenario,
        "extra": evaluation.to_json(dict(extra or {})),
    }


def _shared_compat(records: Iterable[Mapping[str, Any]]) -> str | None:
    modes = {(r.get("protocol") or {}).get("compat") for r in records}
    modes.discard(None)
    return modes.pop() if len(modes) == 1 else None


def results_payload(
    records: Sequence[Mapping[str, Any]],
    *,
    command: str,
    data: str,
    num: int | None = None,
    compat: str | None = None,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The results file (`TOP_LEVEL_KEYS`) around `run_record` records.

    `compat` defaults to the protocol mode all runs share (None if they differ).
    """
    return {
        "schema": SCHEMA,
        "command": command,
        "data": data,
        "num": num,
        "compat": _shared_compat(records) if compat is None else compat,
        "meta": evaluation.to_json(dict(meta or {})),
        "runs": [dict(r) for r in records],
    }


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "-" if value is None else str(value)
    if math.isnan(value):
        return "-"
    return f"{value:.2f}"


def results_markdown(
    payload: Mapping[str, Any], extra_columns: Sequence[str] = ()
) -> str:
    """The markdown table of a results payload, one row per run.

    Columns: `evaluation.TABLE_COLUMNS` (mAR[95:75], AR[95:75], OR, CR, PR),
    then `extra_columns` (any summary keys; `-` where a run lacks one). The
    table ends with the protocol line `Protocol: compat=...`.
    """
    cols = tuple(evaluation.TABLE_COLUMNS) + tuple(
        c for c in extra_columns if c not in evaluation.TABLE_COLUMNS
    )
    lines = [
        "| " + " | ".join(("Model", *cols)) + " |",
        "|" + "---|" * (len(cols) + 1),
    ]
    for run in payload["runs"]:
        label = run.get("label") or run_label(run["name"], run.get("agents", "idm"))
        summary = run.get("summary") or {}
        cells = [_fmt(summary.get(c)) for c in cols]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    compat = payload.get("compat")
    if compat is None:
        modes = {(r.get("protocol") or {}).get("compat") for r in payload["runs"]}
        compat = ",".join(sorted(str(m) for m in modes))
    return "\n".join(lines) + f"\n\nProtocol: compat={compat}\n"


def write_results(
    path: str | pathlib.Path,
    payload: Mapping[str, Any],
    *,
    extra_columns: Sequence[str] = (),
    appendix: str = "",
) -> tuple[pathlib.Path, pathlib.Path]:
    """Writes `payload` to `path` (JSON) and its table to `path` with `.md`.

    `appendix` (markdown) is written after the table, e.g. `carplan eval`'s
    failure breakdown. Returns the two paths.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    path.write_text(json.dumps(evaluation.to_json(payload), indent=2) + "\n")
    md.write_text(results_markdown(payload, extra_columns) + appendix)
    return path, md


# Keys of the legacy `waymax-lite eval` run record, renamed or moved here.
_LEGACY_RECORD_KEYS = {
    "policy",
    "name",
    "agents",
    "compat",
    "protocol",
    "summary",
    "num_scenarios",
    "seconds",
    "scenario_steps_per_s",
    "scenario_ids",
    "per_scenario",
}


def _upgrade_record(record: Mapping[str, Any]) -> dict[str, Any]:
    name = record.get("name", record.get("policy"))
    agents = record.get("agents", "idm")
    per_scenario = dict(record.get("per_scenario") or {})
    if SCENARIO_ID_KEY not in per_scenario and "scenario_ids" in record:
        per_scenario[SCENARIO_ID_KEY] = list(record["scenario_ids"])
    protocol = dict(record.get("protocol") or {})
    if "compat" in record:
        protocol.setdefault("compat", record["compat"])
    return {
        "name": name,
        "label": run_label(name, agents),
        "agents": agents,
        "protocol": protocol,
        "summary": dict(record.get("summary") or {}),
        "num_scenarios": record.get(
            "num_scenarios", len(per_scenario.get(SCENARIO_ID_KEY, []))
        ),
        "seconds": record.get("seconds"),
        "scenario_steps_per_s": record.get("scenario_steps_per_s"),
        "per_scenario": per_scenario,
        "extra": {k: v for k, v in record.items() if k not in _LEGACY_RECORD_KEYS},
    }


def upgrade_results(obj: Any) -> dict[str, Any]:
    """A parsed results file in this schema (older layouts converted).

    Raises:
      ValueError: `obj` is not a results file, or of a newer schema.
    """
    if isinstance(obj, Mapping) and "schema" in obj:
        if obj["schema"] != SCHEMA:
            raise ValueError(f"unsupported results schema {obj['schema']!r}")
        return dict(obj)
    if isinstance(obj, list):  # legacy `carplan eval`: a bare list of records
        return results_payload(
            [_upgrade_record(r) for r in obj], command="carplan eval", data=None
        )
    if isinstance(obj, Mapping) and "runs" in obj:  # legacy `waymax-lite eval`
        return results_payload(
            [_upgrade_record(r) for r in obj["runs"]],
            command="waymax-lite eval",
            data=obj.get("data"),
            num=obj.get("num"),
            compat=obj.get("compat"),
        )
    raise ValueError("not a results file (expected a schema, a runs list or a list)")


def read_results(path: str | pathlib.Path) -> dict[str, Any]:
    """Reads a results JSON written by either command, old layouts included."""
    return upgrade_results(json.loads(pathlib.Path(path).read_text()))
