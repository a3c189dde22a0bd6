"""Shared fixtures: CPU only, the real WOMD files from ../shared/data/womd."""

from __future__ import annotations

import os
import pathlib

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
WOMD_DIR = ROOT.parent / "shared" / "data" / "womd"
WOMD_EXAMPLE = WOMD_DIR / "motion_data_one_example.tfrecord"
WOMD_SCENARIO = WOMD_DIR / "motion_data_one_scenario.tfrecord"


def _require(path: pathlib.Path) -> pathlib.Path:
    if path.exists():
        return path
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but the real WOMD file {path} is missing")
    pytest.skip(f"real WOMD file {path} not found (../shared is absent in this clone)")


@pytest.fixture(scope="session")
def womd_example_path() -> pathlib.Path:
    """The real tf.Example TFRecord (scenario a3bb37c25ce56418)."""
    return _require(WOMD_EXAMPLE)


@pytest.fixture(scope="session")
def womd_scenario_path() -> pathlib.Path:
    """The real Scenario-proto TFRecord (scenario 637f20cafde22ff8)."""
    return _require(WOMD_SCENARIO)
