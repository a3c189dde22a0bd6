"""Batched evaluation sharded over 2 fake CPU devices equals 1 device."""

import json
import os
import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).parent

SCRIPT = """
import json, sys
sys.path.insert(0, {here!r})
import jax
from _scenes import straight_road_scene
from waymax_lite import rollout, runner
states = [straight_road_scene(scenario_id=f"s{{i}}", speeds=(10.0 + i, 6.0, 8.0))
          for i in range(4)]
res = runner.evaluate_policy(states, runner.builtin_sdc_actor("constant_velocity"),
                             rollout.RolloutConfig(agents="idm"), batch_size=2,
                             progress=False)
ep = res.episodes
print(json.dumps({{"devices": jax.device_count(),
                  "PR": ep["PR"].tolist(), "CR": ep["CR"].tolist()}}))
"""


def _run(num_devices):
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        # The suite's flags (conftest) and the device count.
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} "
        f"--xla_force_host_platform_device_count={num_devices}",
    )
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(here=str(HERE))],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_two_devices_match_one():
    one, two = _run(1), _run(2)
    assert one["devices"] == 1 and two["devices"] == 2
    assert one["CR"] == two["CR"]
    for a, b in zip(one["PR"], two["PR"], strict=True):
        assert abs(a - b) < 1e-5
