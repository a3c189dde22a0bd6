"""XLA compile settings of a run: full optimisation, or fast compilation.

A short run (the `tiny` preset, a smoke test, a CI job) spends most of its
time compiling: XLA's LLVM optimisation of the train step, the init and the
closed-loop rollout takes longer than the run's steps. `train.fast_compile`
compiles the run's programs with LLVM's optimisation off (what JAX's
`jax_disable_most_optimizations` does, per program instead of process-wide)
and, on CPU, with XLA's older elemental emitters: on the 2-core CPU the tiny
train step compiles 2.3-2.8x faster and runs about 3x slower. Values change
only at float-rounding level (other instruction selection).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["FAST_COMPILE", "compiler_options", "fast_compile_options"]

# What `jax_disable_most_optimizations` sets (jax/_src/compiler.py).
FAST_COMPILE = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}
# CPU only: the fusion emitters compile the tiny train step about 1.3x slower.
_CPU_FAST_COMPILE = {"xla_cpu_use_fusion_emitters": False}


def _known(options: dict[str, Any]) -> bool:
    """Whether this jaxlib accepts the options (an unknown one raises)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=options)(jnp.zeros(()))
    except Exception:  # noqa: BLE001 (JaxRuntimeError: "No such compile option")
        return False
    return True


def fast_compile_options() -> tuple[tuple[str, Any], ...]:
    """The fast-compile options this jaxlib knows, for JAX's default backend.

    Returned as sorted `(name, value)` pairs (hashable); an option a newer
    jaxlib dropped is left out rather than failing every compile. Empty when
    the process compiles for speed already (`jax_disable_most_optimizations`,
    as the tests do): per-program options on top of it only cost compile time
    (the tiny train + resume test's first run: 123 -> 162 s).
    """
    if jax.config.read("jax_disable_most_optimizations"):
        return ()
    return _known_fast_options(jax.default_backend())


@functools.cache
def _known_fast_options(backend: str) -> tuple[tuple[str, Any], ...]:
    wanted = dict(FAST_COMPILE)
    if backend == "cpu":
        wanted.update(_CPU_FAST_COMPILE)
    return tuple(sorted((k, v) for k, v in wanted.items() if _known({k: v})))


def compiler_options(fast: bool) -> dict[str, Any] | None:
    """`jax.jit(..., compiler_options=...)` for a run: None = XLA's defaults."""
    return (dict(fast_compile_options()) or None) if fast else None
