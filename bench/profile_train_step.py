"""Where the train step's time goes: forward / gradient medians and the top XLA ops.

Times the policy forward and the gradient of the training task's loss (with the
state perturbation) on one fixed batch of synthetic samples, then traces two gradient
calls with `jax.profiler` and attributes the executed XLA ops to the model code
that emitted them (the `op_name` metadata of the compiled HLO). Prints one JSON
object:

    python bench/profile_train_step.py --config cpu --batch 32 --top 12
    python bench/profile_train_step.py --config cpu --compare-plain   # same-run A/B

`--compare-plain` also times the PointNet encoders with the per-point projection
as its own matmul of the expanded features (the formulation before the composed
kernel of `layers.PointsEncoder`; the same function) and reports the ratios.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import pathlib
import re
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import flax.linen as nn  # noqa: E402

from carplan_jax import config as _config  # noqa: E402
from carplan_jax import policy  # noqa: E402
from carplan_jax.model import layers  # noqa: E402
from carplan_jax.training import task as task_lib  # noqa: E402
from carplan_jax.training.provenance import cpu_model  # noqa: E402


class PlainPointsEncoder(layers.PointsEncoder):
    """`layers.PointsEncoder` with `point_proj` applied to the expanded features."""

    @nn.compact
    def __call__(self, x, mask):
        h1 = self.hidden
        a = nn.relu(layers.LayerNorm()(layers.Dense(h1)(x)))
        h = layers.Dense(2 * h1)(a)
        pooled = layers.masked_max(h, mask)
        h = layers.Dense(2 * h1, name="point_proj")(h)
        h = (
            h
            + layers.Dense(2 * h1, use_bias=False, name="pool_proj")(pooled)[
                ..., None, :
            ]
        )
        h = layers.Dense(self.dim)(nn.relu(layers.LayerNorm()(h)))
        return layers.masked_max(h, mask)


def _task(cfg, n: int):
    """The training task (loss and data pipeline) with a store of `n` samples."""
    tc = dataclasses.replace(
        cfg.train,
        batch_size=n,
        eval_size=0,
        shuffle=False,
        train_samples=n,
        num_workers=1,
    )
    return task_lib.make_task(dataclasses.replace(cfg, train=tc))


def _op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> the model code path in its `op_name` metadata."""
    out = {}
    for m in re.finditer(r'^\s*%?([\w.\-]+) = .*?op_name="([^"]+)"', hlo_text, re.M):
        out[m.group(1)] = m.group(2)
    return out


def _top_ops(fn, args, hlo_text: str, top: int) -> list[dict]:
    names = _op_names(hlo_text)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(2):
                jax.block_until_ready(fn(*args))
        path = glob.glob(f"{d}/**/perfetto_trace.json.gz", recursive=True)[0]
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            total[e["name"]] += e.get("dur", 0) / 2e3  # ms per call
    step_ms = sum(total.values())
    rows = []
    for name, ms in total.most_common(top):
        where = re.sub(r"^jit\([^)]*\)/", "", names[name])
        rows.append(
            {
                "op": name,
                "ms": round(ms, 1),
                "share": round(ms / step_ms, 3),
                "code": where,
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--top", type=int, default=12, help="XLA ops listed (0: none)")
    ap.add_argument("--compare-plain", action="store_true")
    args = ap.parse_args(argv)
    cfg = _config.load_config(args.config, args.overrides)
    task = _task(cfg, args.batch)
    batch = jax.tree.map(jnp.asarray, next(task.train_batches(0)))
    params = task.init_params(jax.random.key(0))
    key = jax.random.key(1)

    def loss(p, b, k):  # the train step's loss, perturbation included
        return task.loss_fn(p, b, k)[0]

    def forward(p, b):
        return policy.apply_net(p["policy"], b.features, cfg)[0].trajectories

    def build() -> dict:
        t0 = time.perf_counter()
        grad = jax.jit(jax.grad(loss)).lower(params, batch, key).compile()
        compile_s = time.perf_counter() - t0
        fwd = jax.jit(forward).lower(params, batch).compile()
        return {"grad": grad, "forward": fwd, "grad_compile_s": round(compile_s, 1)}

    variants = {"": build()}
    if args.compare_plain:
        composed = layers.PointsEncoder
        layers.PointsEncoder = PlainPointsEncoder
        try:
            variants["plain_"] = build()
        finally:
            layers.PointsEncoder = composed
    # Interleaved repeats, so that a change in the machine's load hits every
    # variant alike.
    times = {(tag, fn): [] for tag in variants for fn in ("forward", "grad")}
    for rep in range(args.repeats + 1):
        for tag, fns in variants.items():
            for fn in ("forward", "grad"):
                a = (params, batch) if fn == "forward" else (params, batch, key)
                t0 = time.perf_counter()
                jax.block_until_ready(fns[fn](*a))
                if rep:  # the first call of each is a warm-up
                    times[(tag, fn)].append(time.perf_counter() - t0)
    out = {
        "config": args.config,
        "batch": args.batch,
        "repeats": args.repeats,
        "machine": f"{cpu_model()}, {os.cpu_count()} CPUs",
        "jax": jax.__version__,
        "devices": str(jax.devices()),
    }
    for tag, fns in variants.items():
        for fn in ("forward", "grad"):
            out[f"{tag}{fn}_s"] = round(float(np.median(times[(tag, fn)])), 4)
        out[f"{tag}grad_compile_s"] = fns["grad_compile_s"]
    if args.compare_plain:
        for fn in ("forward", "grad"):
            out[f"plain_over_composed_{fn}"] = round(
                out[f"plain_{fn}_s"] / out[f"{fn}_s"], 3
            )
    if args.top:
        out["top_ops_of_grad"] = _top_ops(
            variants[""]["grad"],
            (params, batch, key),
            variants[""]["grad"].as_text(),
            args.top,
        )
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
