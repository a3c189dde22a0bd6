"""Fixtures for the carplan_jax tests: the tiny config and small scenes."""

from __future__ import annotations

import pathlib
import sys

import jax
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import scenes  # noqa: E402

from carplan_jax import config as _config  # noqa: E402
from carplan_jax import features as _features  # noqa: E402
from carplan_jax import policy as _policy  # noqa: E402
from carplan_jax.features import reference_lines as _rl

jit_item = jax.jit(_features.build_batch_item, static_argnums=2)


@pytest.fixture(scope="session")
def tiny_cfg():
    return _config.load_config("tiny")


@pytest.fixture(scope="session")
def scene():
    return scenes.make_scene()


@pytest.fixture(scope="session")
def scene_lines(scene, tiny_cfg):
    return _rl.build_reference_lines(scene, tiny_cfg.features)


@pytest.fixture(scope="session")
def tiny_params(tiny_cfg):
    return jax.jit(_policy.init_train, static_argnums=1)(jax.random.key(0), tiny_cfg)


@pytest.fixture(scope="session")
def tiny_item(scene, scene_lines, tiny_cfg):
    return jit_item(scene, scene_lines, tiny_cfg.features)
