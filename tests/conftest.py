"""Shared fixtures: CPU only, the real WOMD files from ../shared/data/womd."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Most of the suite's time is XLA compiling the same tiny model in several
# processes (xdist workers, resume / multi-device children): share the compiled
# programs through JAX's persistent cache (children inherit the variables).
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(ROOT / ".pytest_cache" / "xla-cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# The tests run small programs once or a few times: XLA's optimisation passes
# cost more than they save (a third of the suite's time on 2 cores). Children
# inherit it, so they share the cached programs of this process and each other.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA's CPU fusion emitters take about twice as long to compile the tiny model's
# train step as the older elemental emitters (13 s against 22 s); the suite is
# almost all compiling. An unknown flag aborts the process, so a newer jaxlib
# that drops it is probed first (once; workers and children inherit the answer).
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _with_fast_compile() -> None:
    if os.environ.get("CARPLAN_TEST_FAST_COMPILE") is None:
        flags = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAG}".strip()
        probe = subprocess.run(
            [sys.executable, "-c", "import jax; jax.devices()"],
            env={**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"},
            capture_output=True,
            timeout=300,
        )
        os.environ["CARPLAN_TEST_FAST_COMPILE"] = str(int(probe.returncode == 0))
    flags = os.environ.get("XLA_FLAGS", "")
    known = os.environ["CARPLAN_TEST_FAST_COMPILE"] == "1"
    if known and FAST_COMPILE_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()


_with_fast_compile()
WOMD_DIR = ROOT.parent / "shared" / "data" / "womd"
WOMD_EXAMPLE = WOMD_DIR / "motion_data_one_example.tfrecord"
WOMD_SCENARIO = WOMD_DIR / "motion_data_one_scenario.tfrecord"


def _require(path: pathlib.Path) -> pathlib.Path:
    if path.exists():
        return path
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but the real WOMD file {path} is missing")
    pytest.skip(f"real WOMD file {path} not found (../shared is absent in this clone)")


@pytest.fixture
def xla_optimized(monkeypatch):
    """XLA's optimisation passes on for one test (and the processes it starts).

    For tests whose programs run long enough that optimising them pays (the
    suite default skips the passes): unoptimised, a data audit's metric kernels
    run about 12x slower. Programs compiled before in the same process keep the
    setting they were compiled with (jit's in-memory cache ignores the flag).
    """
    import jax  # noqa: PLC0415

    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="session")
def womd_example_path() -> pathlib.Path:
    """The real tf.Example TFRecord (scenario a3bb37c25ce56418)."""
    return _require(WOMD_EXAMPLE)


@pytest.fixture(scope="session")
def womd_scenario_path() -> pathlib.Path:
    """The real Scenario-proto TFRecord (scenario 637f20cafde22ff8)."""
    return _require(WOMD_SCENARIO)
