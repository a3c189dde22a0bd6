"""LatentDriver's episode scoring and aggregation.

Per episode, from the SDC metrics of the pre-step states t = 10..89:
OR = any offroad, CR = any overlap, PR = progress at the last evaluated step
(not the max), AR@tau = (progress ever > tau) and not OR and not CR, for
tau in `AR_THRESHOLDS`. Over episodes: means of each, AR[95:75] = mean over tau,
per intention class the same, and mAR[95:75] = the unweighted mean over the
classes that have at least one episode. Reported values are x100.

`episode_results` is jittable jnp (batched over leading dims); `intention_class`,
`aggregate`, `results_table` and `to_json` are host-side numpy / Python.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

AR_THRESHOLDS = (0.75, 0.80, 0.85, 0.90, 0.95)
INTENTION_CLASSES = (
    "stationary_",
    "straight_",
    "turning_left",
    "turning_right",
    "U-turn_left",
)
STATIONARY, STRAIGHT, TURNING_LEFT, TURNING_RIGHT, UTURN_LEFT = range(5)

# Intention labelling thresholds (LatentDriver's curve identification).
STATIONARY_LENGTH = 3.0  # [m]
RESAMPLE_SPACING = 1.0  # [m]
UTURN_CURVATURE = 0.18  # [1/m]
TURN_CURVATURE_LOW = 0.03
TURN_CURVATURE_HIGH = 0.10
TURN_YAW_CHANGE = 0.2  # [rad]

AR_MEAN_KEY = "AR[95:75]"
MAR_KEY = "mAR[95:75]"
TABLE_COLUMNS = (MAR_KEY, AR_MEAN_KEY, "OR", "CR", "PR")


def ar_key(tau: float) -> str:
    """Result key of AR at threshold `tau`, e.g. `AR@0.75`."""
    return f"AR@{tau:.2f}"


AR_KEYS = tuple(ar_key(t) for t in AR_THRESHOLDS)
EPISODE_KEYS = ("OR", "CR", "PR", *AR_KEYS, AR_MEAN_KEY)


# --------------------------------------------------------------------------------
# Intention labels


def intention_class(log_xy: Any, log_yaw: Any, valid: Any = None) -> int:
    """Intention class of a logged SDC trajectory (host numpy).

    Uses the valid points (all if `valid` is None). Path length < 3 m ->
    stationary. Else the path is resampled every ~1 m (`int(length)` samples,
    evenly spaced in arc length); curvature at each interior sample = turn angle
    between its two segments / mean segment length; `kmax` = max |curvature|
    (rounded to 2 dp), its side = sign of the cross product there (+ left);
    `dyaw = |yaw_first - yaw_last|` (not wrapped, rounded to 2 dp, as
    LatentDriver). U-turn if `kmax >= 0.18` (right U-turns count as
    turning_right); turning if `0.03 < kmax < 0.18 and dyaw > 0.2` or
    `0.10 < kmax < 0.18`; otherwise straight.

    Args:
      log_xy: `(T, 2)` logged SDC positions.
      log_yaw: `(T,)` logged SDC headings.
      valid: `(T,)` bool or None.

    Returns:
      An index into `INTENTION_CLASSES`.
    """
    xy = np.asarray(log_xy, np.float64)
    yaw = np.asarray(log_yaw, np.float64)
    mask = np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool)
    xy, yaw = xy[mask], yaw[mask]
    if len(xy) < 2:
        return STATIONARY
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    if length < STATIONARY_LENGTH:
        return STATIONARY
    n = max(int(length / RESAMPLE_SPACING), 3)
    s = np.linspace(0.0, length, n)
    # Drop zero-length segments so interpolation is well defined.
    keep = np.concatenate([[True], seg > 0])
    rs = np.stack(
        [np.interp(s, cum[keep], xy[keep, i]) for i in range(2)], axis=-1
    )  # (n, 2)
    d = np.diff(rs, axis=0)  # (n-1, 2)
    a, b = d[:-1], d[1:]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = np.sum(a * b, axis=-1)
    turn = np.arctan2(cross, dot)
    seg_len = 0.5 * (np.linalg.norm(a, axis=-1) + np.linalg.norm(b, axis=-1))
    curv = np.abs(turn) / np.maximum(seg_len, 1e-9)
    j = int(np.argmax(curv))
    kmax = round(float(curv[j]), 2)
    left = cross[j] > 0
    dyaw = round(abs(float(yaw[0] - yaw[-1])), 2)
    if kmax >= UTURN_CURVATURE:
        return UTURN_LEFT if left else TURNING_RIGHT
    turning = (
        TURN_CURVATURE_LOW < kmax < UTURN_CURVATURE and dyaw > TURN_YAW_CHANGE
    ) or (TURN_CURVATURE_HIGH < kmax < UTURN_CURVATURE)
    if turning:
        return TURNING_LEFT if left else TURNING_RIGHT
    return STRAIGHT


# --------------------------------------------------------------------------------
# Per-episode results


def episode_results(
    overlap: jax.Array,
    offroad: jax.Array,
    progress: jax.Array,
    valid: jax.Array,
) -> dict[str, jax.Array]:
    """Per-episode OR, CR, PR and AR@tau from per-step SDC metrics (jittable).

    Inputs are the metrics of the evaluated pre-step states only (LatentDriver:
    t = 10..89, so T = 80), time last. Like LatentDriver, a step whose metric is
    invalid counts as 0 (`masked_value`), so PR is 0 if the SDC is invalid at the
    last step.

    Args:
      overlap: `(..., T)` SDC overlap value (> 0 = collision).
      offroad: `(..., T)` SDC offroad value (> 0 = offroad).
      progress: `(..., T)` SDC LD progression.
      valid: `(..., T)` bool, the SDC metrics are valid at that step.

    Returns:
      `{key: (...) float32}` for keys `EPISODE_KEYS`: OR, CR in {0, 1}; PR =
      progress at the last step; `AR@tau` in {0, 1}; `AR[95:75]` their mean.
    """
    valid = jnp.asarray(valid, bool)
    zero = jnp.zeros((), jnp.float32)
    ov = jnp.where(valid, jnp.asarray(overlap, jnp.float32), zero)
    off = jnp.where(valid, jnp.asarray(offroad, jnp.float32), zero)
    prog = jnp.where(valid, jnp.asarray(progress, jnp.float32), zero)
    collided = jnp.any(ov > 0, axis=-1)
    offroaded = jnp.any(off > 0, axis=-1)
    clean = ~(collided | offroaded)
    best = jnp.max(prog, axis=-1)
    out = {
        "OR": offroaded.astype(jnp.float32),
        "CR": collided.astype(jnp.float32),
        "PR": prog[..., -1],
    }
    ars = [((best > tau) & clean).astype(jnp.float32) for tau in AR_THRESHOLDS]
    for key, ar in zip(AR_KEYS, ars, strict=True):
        out[key] = ar
    out[AR_MEAN_KEY] = jnp.mean(jnp.stack(ars, -1), axis=-1)
    return out


# --------------------------------------------------------------------------------
# Aggregation


def _means(per_episode: Mapping[str, np.ndarray], sel: np.ndarray) -> dict:
    return {k: 100.0 * float(np.mean(per_episode[k][sel])) for k in EPISODE_KEYS}


def aggregate(per_episode: Mapping[str, Any], intention: Any) -> dict[str, Any]:
    """Benchmark numbers over episodes, x100 as LatentDriver reports them (host).

    Args:
      per_episode: `episode_results` output, each `(N,)` (leading dims are
        flattened).
      intention: `(N,)` int class index into `INTENTION_CLASSES`.

    Returns:
      A JSON-friendly dict: `num_episodes`; `OR`, `CR`, `PR`, `AR@tau`,
      `AR[95:75]` (episode means); `mAR[95:75]` (unweighted mean of the per-class
      AR[95:75] over classes with >= 1 episode); `per_class[name]` with `count`
      and the same keys (None when the class is empty); `class_mean[key]`
      (class-averaged value of every key, "Average_over_class").
    """
    pe = {k: np.asarray(per_episode[k], np.float64).reshape(-1) for k in EPISODE_KEYS}
    cls = np.asarray(intention, np.int64).reshape(-1)
    n = cls.shape[0]
    for k, v in pe.items():
        if v.shape[0] != n:
            raise ValueError(f"per_episode[{k!r}] has {v.shape[0]} episodes, not {n}")
    if n == 0:
        raise ValueError("aggregate needs at least one episode")
    if np.any((cls < 0) | (cls >= len(INTENTION_CLASSES))):
        raise ValueError(f"intention classes must be in [0, {len(INTENTION_CLASSES)})")
    out: dict[str, Any] = {"num_episodes": int(n)}
    out.update(_means(pe, np.ones(n, bool)))
    per_class: dict[str, Any] = {}
    present = []
    for c, name in enumerate(INTENTION_CLASSES):
        sel = cls == c
        count = int(sel.sum())
        if count:
            per_class[name] = {"count": count, **_means(pe, sel)}
            present.append(per_class[name])
        else:
            per_class[name] = {"count": 0, **{k: None for k in EPISODE_KEYS}}
    out["per_class"] = per_class
    out["class_mean"] = {
        k: float(np.mean([p[k] for p in present])) for k in EPISODE_KEYS
    }
    out[MAR_KEY] = out["class_mean"][AR_MEAN_KEY]
    return out


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.2f}"


def results_table(
    rows: Mapping[str, Mapping[str, Any]], include_ar_tau: bool = False
) -> str:
    """A markdown table, one row per `aggregate` result.

    Columns: mAR[95:75], AR[95:75], OR, CR, PR, then AR@tau if `include_ar_tau`.
    """
    cols = TABLE_COLUMNS + (AR_KEYS if include_ar_tau else ())
    lines = [
        "| " + " | ".join(("Model",) + cols) + " |",
        "|" + "---|" * (len(cols) + 1),
    ]
    for name, agg in rows.items():
        cells = [_fmt(agg.get(c)) for c in cols]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines) + "\n"


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(obj).tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def to_json(results: Any) -> Any:
    """A JSON-serialisable copy of `aggregate` results (or any nest of them).

    numpy / jax arrays become lists, numpy scalars Python numbers, non-finite
    floats None; `json.dumps(to_json(x))` always works.
    """
    return _jsonable(results)


def dumps_json(results: Any, path: str | None = None, indent: int = 2) -> str:
    """`to_json(results)` as a JSON string; also written to `path` if given."""
    text = json.dumps(to_json(results), indent=indent)
    if path is not None:
        with open(path, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    return text
