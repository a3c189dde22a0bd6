"""The numbers of the ablation diagnosis, from arrays and results files.

Pure numpy over what `diagnose` collects from the trained models: per-class
closed-loop AR of a results payload, a ridge-regression probe of the encoder's
tokens, the DispHead's displacement error, and the router's expert loads and
the information its top-1 choice carries about scene classes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from waymax_lite import evaluation, results

__all__ = [
    "displacement_error",
    "information_ratio",
    "per_class_ar",
    "probe_displacement",
    "ridge_probe",
    "router_statistics",
]


def per_class_ar(
    payload: Mapping[str, Any], synthetic_config: Any = None
) -> dict[str, dict[str, dict[str, float]]]:
    """AR[95:75] of one results payload per synthetic layout and intention class.

    Args:
      payload: a `waymax_lite.results` payload (its first run's per-scenario
        values); scenario ids must be synthetic ids (`sv-...`) for the layouts.
      synthetic_config: the generator's config (None: the default).

    Returns:
      `{'layout': {name: {'AR': x100 mean, 'n': scenes}}, 'intention': {...}}`,
      classes without scenes left out.
    """
    from waymax_lite import synthetic  # noqa: PLC0415

    ps = payload["runs"][0]["per_scenario"]
    ar = 100.0 * np.asarray(ps[evaluation.AR_MEAN_KEY], np.float64)
    layouts = [
        synthetic.scenario_layout(*synthetic.parse_scenario_id(sid), synthetic_config)
        for sid in ps[results.SCENARIO_ID_KEY]
    ]
    intentions = [evaluation.INTENTION_CLASSES[int(c)] for c in ps["intention"]]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for kind, labels, names in (
        ("layout", layouts, synthetic.LAYOUTS),
        ("intention", intentions, evaluation.INTENTION_CLASSES),
    ):
        arr = np.asarray(labels)
        out[kind] = {
            name: {"AR": float(ar[arr == name].mean()), "n": int((arr == name).sum())}
            for name in names
            if (arr == name).any()
        }
    return out


def ridge_probe(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    l2: float = 1e-2,
) -> dict[str, float]:
    """Ridge regression `y ~ x W + b` fitted on train rows, scored on test rows.

    Args:
      x_train, x_test: `(n, F)` inputs.
      y_train, y_test: `(n, T, 2)` displacement targets [m].
      l2: ridge penalty relative to the mean squared input (scale-free).

    Returns:
      `{'r2': 1 - SSE / SST over every test coordinate (SST about the train
      mean), 'error_m': mean L2 error over the test rows and steps,
      'horizon_error_m': the same at the last step, 'rows': test rows}`.
    """
    x_train = np.asarray(x_train, np.float64)
    x_test = np.asarray(x_test, np.float64)
    yt = np.asarray(y_train, np.float64).reshape(len(x_train), -1)
    ys = np.asarray(y_test, np.float64)
    mx, my = x_train.mean(0), yt.mean(0)
    xc = x_train - mx
    gram = xc.T @ xc
    lam = l2 * max(float(np.trace(gram)) / gram.shape[0], 1e-12)
    w = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), xc.T @ (yt - my))
    pred = ((x_test - mx) @ w + my).reshape(ys.shape)
    sse = float(((pred - ys) ** 2).sum())
    sst = float(((ys.reshape(len(ys), -1) - my) ** 2).sum())
    err = np.linalg.norm(pred - ys, axis=-1)
    return {
        "r2": 1.0 - sse / max(sst, 1e-12),
        "error_m": float(err.mean()),
        "horizon_error_m": float(err[:, -1].mean()),
        "rows": int(len(ys)),
    }


def _token_pairs(scene: np.ndarray) -> np.ndarray:
    """`(B, 1 + N, D)` scene tokens -> `(B, N, 2D)` `[F_av ; F_j]` (the DispHead's
    input)."""
    av = np.broadcast_to(scene[:, :1], scene[:, 1:].shape)
    return np.concatenate([av, scene[:, 1:]], -1)


def _element_targets(targets: Any) -> tuple[np.ndarray, np.ndarray]:
    """Displacements `(B, N, T, 2)` of agents then map elements and their validity."""
    disp = np.concatenate(
        [np.asarray(targets.disp_agent), np.asarray(targets.disp_map)], 1
    )
    valid = np.concatenate(
        [np.asarray(targets.disp_agent_valid), np.asarray(targets.disp_map_valid)], 1
    )
    return disp, valid


def probe_displacement(
    scene: np.ndarray, targets: Any, num_agents: int, l2: float = 1e-2
) -> dict[str, dict[str, float]]:
    """`ridge_probe` of the displacements from the token pairs, per element kind.

    Rows are elements valid at every future step; the first half of the
    samples fit the probe, the second half score it.

    Args:
      scene: `(B, 1 + N, D)` encoder tokens (token 0 the AV, then `num_agents`
        agents, then the map elements).
      targets: `types.Targets` with leading `(B,)`.
      num_agents: agent tokens N_a.
      l2: ridge penalty (see `ridge_probe`).
    """
    pairs = _token_pairs(np.asarray(scene, np.float64))
    disp, valid = _element_targets(targets)
    full = valid.all(-1)
    half = len(pairs) // 2
    out = {}
    for kind, sl in (
        ("agents", slice(0, num_agents)),
        ("map", slice(num_agents, None)),
    ):
        rows = [
            (pairs[lo:hi, sl][full[lo:hi, sl]], disp[lo:hi, sl][full[lo:hi, sl]])
            for lo, hi in ((0, half), (half, len(pairs)))
        ]
        (xa, ya), (xb, yb) = rows
        if len(xa) > pairs.shape[-1] and len(xb):
            out[kind] = ridge_probe(xa, ya, xb, yb, l2)
    return out


def displacement_error(
    pred: np.ndarray, targets: Any, num_agents: int
) -> dict[str, dict[str, float]]:
    """The DispHead's error per element kind.

    Args:
      pred: `(B, N, T, 2)` predicted displacements [m] (already x disp_scale).
      targets: `types.Targets` with leading `(B,)`.
      num_agents: agent elements N_a (the rest are map elements).

    Returns:
      `{kind: {'error_m': mean over valid (element, step), 'horizon_error_m':
      mean over elements valid at the last step, 'elements': valid elements}}`.
    """
    disp, valid = _element_targets(targets)
    err = np.linalg.norm(np.asarray(pred, np.float64) - disp, axis=-1)
    out = {}
    for kind, sl in (
        ("agents", slice(0, num_agents)),
        ("map", slice(num_agents, None)),
    ):
        e, v = err[:, sl], valid[:, sl]
        if v.any():
            out[kind] = {
                "error_m": float(e[v].mean()),
                "horizon_error_m": float(e[..., -1][v[..., -1]].mean())
                if v[..., -1].any()
                else float("nan"),
                "elements": int(v.any(-1).sum()),
            }
    return out


def information_ratio(a: np.ndarray, b: np.ndarray) -> float:
    """I(a; b) / H(b) of two label arrays (0 when b has a single value)."""
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    joint = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(joint, (ai, bi), 1.0)
    joint /= joint.sum()
    pa, pb = joint.sum(1), joint.sum(0)
    nz = joint > 0
    mi = float((joint[nz] * np.log(joint[nz] / np.outer(pa, pb)[nz])).sum())
    hb = float(-(pb[pb > 0] * np.log(pb[pb > 0])).sum())
    return mi / hb if hb > 0 else 0.0


def router_statistics(
    probs: np.ndarray,
    selected: np.ndarray,
    query_valid: np.ndarray,
    labels: Mapping[str, Sequence[str]],
) -> list[dict[str, Any]]:
    """Per MoE layer: expert loads and what the top-1 expert says about classes.

    Args:
      probs: `(B, L, R, K, E)` router softmax scores.
      selected: `(B, L, R, K, E)` bool top-K membership.
      query_valid: `(B, R)` bool valid reference lines (their K queries count).
      labels: `kind -> (B,)` class name of every sample (e.g. its layout).

    Returns:
      One dict per layer: `load` (E,) share of the top-K slots per expert,
      `dead` experts never selected, `top1_share` the most loaded expert's
      share of top-1 choices, `info/<kind>` I(top-1 expert; class) / H(class),
      and `by_<kind>` class -> (E,) top-1 distribution.
    """
    probs, selected = np.asarray(probs), np.asarray(selected)
    b, layers, r, k, e = probs.shape
    valid = np.broadcast_to(
        np.asarray(query_valid)[:, None, :, None], (b, layers, r, k)
    )
    out = []
    for li in range(layers):
        v = valid[:, li]
        sel = selected[:, li][v]  # (tokens, E)
        top1 = probs[:, li].argmax(-1)[v]  # (tokens,)
        sample = np.broadcast_to(np.arange(b)[:, None, None], (b, r, k))[v]
        load = sel.sum(0) / max(sel.sum(), 1)
        counts = np.bincount(top1, minlength=e)
        layer: dict[str, Any] = {
            "load": load.tolist(),
            "dead": int((sel.sum(0) == 0).sum()),
            "top1_share": float(counts.max() / max(counts.sum(), 1)),
        }
        for kind, lab in labels.items():
            cls = np.asarray(lab)[sample]
            layer[f"info/{kind}"] = information_ratio(top1, cls)
            layer[f"by_{kind}"] = {
                str(c): (np.bincount(top1[cls == c], minlength=e) / (cls == c).sum())
                .round(4)
                .tolist()
                for c in np.unique(cls)
            }
        out.append(layer)
    return out
