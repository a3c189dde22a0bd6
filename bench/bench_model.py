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

import jax

from carplan_jax import config as _config
from carplan_jax.evaluation import cost

VARIANTS = {
    "baseline": ["model.use_dpe=false", "model.use_sse=false"],
    "baseline_dpe": ["model.use_dpe=true", "model.use_sse=false"],
    "cmd_mlp_router": ["model.use_dpe=true", "model.use_sse=true", "model.router=mlp"],
    "carplan": ["model.use_dpe=true", "model.use_sse=true"],
}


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
        out["variants"][name] = cost.policy_cost(cfg, args.seconds)
        print(name, out["variants"][name], flush=True, file=__import__("sys").stderr)
    v = out["variants"]
    if "baseline" in v and "carplan" in v:
        out["cmd_flops_overhead"] = round(
            v["carplan"]["gflops_per_plan"] / v["baseline"]["gflops_per_plan"] - 1, 4
        )
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
