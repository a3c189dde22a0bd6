"""Benchmark of the CarPLAN policy: params, XLA FLOPs, compile time, plans/s.

Prints one JSON object. For each variant of the chosen preset (PLUTO-style
baseline, baseline + DPE, + CMD with an MLP router, full CarPLAN) it reports:
policy / training parameter counts, XLA-counted FLOPs of one `plan` call at batch
1 (`jit(plan).lower(...).compile().cost_analysis()`; 1 MAC = 2 FLOPs, the
paper's numbers are likely MACs), compile time and steady-state plans/s at batch
1 and 32 (inputs fully populated: every agent, map and reference-line slot valid).

Usage: python bench/bench_model.py [--config paper] [--set k=v ...]
       [--variants baseline,baseline_dpe,cmd_mlp,carplan] [--seconds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import config as _config
from carplan_jax import features as _features
from carplan_jax import policy, types

VARIANTS = {
    "baseline": ["model.use_dpe=false", "model.use_sse=false"],
    "baseline_dpe": ["model.use_dpe=true", "model.use_sse=false"],
    "cmd_mlp_router": ["model.use_dpe=true", "model.use_sse=true", "model.router=mlp"],
    "carplan": ["model.use_dpe=true", "model.use_sse=true"],
}


def full_features(cfg: _config.ExperimentConfig, batch: int, seed: int = 0):
    """Random, fully valid features of the configured caps, `(batch, ...)`."""
    rng = np.random.default_rng(seed)
    f = _features.dummy_features(cfg.features)

    def fill(x):
        if x.dtype == jnp.bool_:
            return jnp.ones(x.shape, bool)
        if jnp.issubdtype(x.dtype, jnp.integer):
            return jnp.asarray(rng.integers(0, 3, x.shape), jnp.int32)
        return jnp.asarray(rng.normal(0.0, 10.0, x.shape), jnp.float32)

    f = jax.tree.map(fill, f)
    f = f.replace(agent_index=jnp.arange(cfg.features.num_agents, dtype=jnp.int32))
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), f)


def count(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


def _throughput(fn, params, feats, seconds: float) -> float:
    jax.block_until_ready(fn(params, feats))
    n, t0 = 0, time.perf_counter()
    while True:
        jax.block_until_ready(fn(params, feats))
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return n * feats.av_state.shape[0] / dt


def bench_variant(cfg: _config.ExperimentConfig, seconds: float) -> dict:
    params = policy.init_train(jax.random.key(0), cfg)
    fn = jax.jit(lambda p, f: policy.plan(p, f, cfg))
    res: dict = {
        "policy_params": count(params["policy"]),
        "train_params": count(params),
        "disp_head_params": count(params["disp_head"]),
    }
    for batch in (1, 32):
        feats = full_features(cfg, batch)
        t0 = time.perf_counter()
        compiled = fn.lower(params["policy"], feats).compile()
        res[f"compile_s_b{batch}"] = round(time.perf_counter() - t0, 2)
        if batch == 1:
            cost = compiled.cost_analysis()
            cost = cost[0] if isinstance(cost, list | tuple) else cost
            res["gflops_per_plan"] = round(float(cost["flops"]) / 1e9, 4)
            res["gmacs_per_plan"] = round(float(cost["flops"]) / 2e9, 4)
        res[f"plans_per_s_b{batch}"] = round(
            _throughput(compiled, params["policy"], feats, seconds), 2
        )
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args(argv)
    base = _config.load_config(args.config, args.overrides)
    out = {
        "config": args.config,
        "overrides": args.overrides,
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax": jax.__version__,
        "features": _config.to_dict(base.features),
        "variants": {},
    }
    for name in args.variants.split(","):
        cfg = _config.override(base, VARIANTS[name])
        out["variants"][name] = bench_variant(cfg, args.seconds)
        print(name, out["variants"][name], flush=True, file=__import__("sys").stderr)
    v = out["variants"]
    if "baseline" in v and "carplan" in v:
        out["cmd_flops_overhead"] = round(
            v["carplan"]["gflops_per_plan"] / v["baseline"]["gflops_per_plan"] - 1, 4
        )
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    del types
    main()
