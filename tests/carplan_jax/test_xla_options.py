"""`train.fast_compile`: the options this jaxlib knows, their values, and that they
reach the closed-loop rollout (the train step / init / validation: test_train)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import config as _config
from carplan_jax import evaluation
from carplan_jax.training import xla_options
from waymax_lite import rollout

BOGUS = "xla_no_such_option_for_this_test"


@pytest.fixture
def fresh_probe():
    xla_options._known_fast_options.cache_clear()
    yield
    xla_options._known_fast_options.cache_clear()


def test_no_options_on_top_of_a_process_that_compiles_for_speed():
    # The suite runs with jax_disable_most_optimizations (conftest).
    assert jax.config.read("jax_disable_most_optimizations")
    assert xla_options.fast_compile_options() == ()
    assert xla_options.compiler_options(True) is None


def test_fast_compile_options_are_the_known_ones(
    xla_optimized, fresh_probe, monkeypatch
):
    got = dict(xla_options.fast_compile_options())
    assert got["xla_backend_optimization_level"] == 0
    assert got["xla_llvm_disable_expensive_passes"] is True
    if jax.default_backend() == "cpu":
        assert got["xla_cpu_use_fusion_emitters"] is False
    assert xla_options.compiler_options(True) == got
    assert xla_options.compiler_options(False) is None
    # An option this jaxlib does not know is left out, not passed to XLA.
    monkeypatch.setitem(xla_options.FAST_COMPILE, BOGUS, True)
    xla_options._known_fast_options.cache_clear()
    assert dict(xla_options.fast_compile_options()) == got


def test_a_fast_compiled_program_computes_the_same_values(xla_optimized):
    def f(x):
        return jnp.tanh(x @ x.T) * jnp.exp(-x.sum(-1, keepdims=True))

    x = jax.random.normal(jax.random.key(0), (16, 8))
    options = xla_options.compiler_options(True)
    assert options  # fast against XLA's full optimisation
    fast = jax.jit(f, compiler_options=options)(x)
    np.testing.assert_allclose(fast, jax.jit(f)(x), rtol=1e-5, atol=1e-6)


def test_fast_compile_reaches_the_closed_loop_rollout(xla_optimized, monkeypatch):
    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs.get("compiler_options"))
        return lambda *a: None

    monkeypatch.setattr(rollout, "make_batched_rollout", spy)
    dev = evaluation.DevSet(states=None, inputs=None, intention=np.zeros(2, np.int32))
    fast = xla_options.compiler_options(True)
    assert fast
    for name, want in (("tiny", fast), ("cpu", None)):
        cfg = _config.load_config(name)
        evaluation.ClosedLoopValidator(cfg, dev)
        assert seen[-1] == want, name
    assert _config.load_config("tiny").train.fast_compile
    assert not _config.load_config("paper").train.fast_compile
