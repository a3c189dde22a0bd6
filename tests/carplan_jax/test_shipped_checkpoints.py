"""The shipped checkpoints plan as they did when they were trained.

Golden plans (the selected trajectory and every mode's logit) of the shipped
checkpoints on two hand-built scenes are stored in `golden/shipped_plans.npz`,
and the closed-loop drive of `carplan_cpu` on two synthetic-val scenes
(reactive agents: the SDC's trajectory and its per-step metrics) in
`golden/shipped_rollouts.npz`; a change of the model code, of a config default,
of the features or of the rollout that moves them fails here. Regenerate only
for a deliberate change of behaviour:

    python tests/carplan_jax/test_shipped_checkpoints.py --write
"""

from __future__ import annotations

import pathlib
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import scenes  # noqa: E402

from carplan_jax import evaluation, features, policy
from carplan_jax.features import reference_lines
from waymax_lite import rollout, synthetic  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
GOLDEN = pathlib.Path(__file__).parent / "golden" / "shipped_plans.npz"
GOLDEN_ROLLOUTS = pathlib.Path(__file__).parent / "golden" / "shipped_rollouts.npz"
CHECKPOINTS = ("carplan_cpu", "baseline_cpu", "finetuned_cpu")
SCENES = {"straight": {}, "rotated": {"yaw": 0.7, "offset": (30.0, -12.0)}}


def shipped_plans() -> dict[str, np.ndarray]:
    """`{f'{checkpoint}/{scene}/{trajectory|logits}': array}` of the plans."""
    out = {}
    for name in CHECKPOINTS:
        params, cfg = evaluation.load_checkpoint(ROOT / "checkpoints" / name)
        plan = jax.jit(lambda p, f, cfg=cfg: policy.plan(p, f, cfg))
        for scene_name, kwargs in SCENES.items():
            state = scenes.make_scene(**kwargs)
            lines = reference_lines.build_reference_lines(state, cfg.features)
            item = features.build_batch_item(state, lines, cfg.features)
            out_ = plan(params, item.features)
            key = f"{name}/{scene_name}"
            out[f"{key}/trajectory"] = np.asarray(policy.select(out_))
            out[f"{key}/logits"] = np.asarray(out_.logits)
    return out


def shipped_rollouts() -> dict[str, np.ndarray]:
    """carplan_cpu closed loop (reactive agents) on 2 synthetic-val scenes.

    `{'sdc_trajectory': (2, T, 3) x, y, yaw; 'overlap' | 'offroad' | 'progress':
    (2, S)}` of one batched rollout.
    """
    params, cfg = evaluation.load_checkpoint(ROOT / "checkpoints" / "carplan_cpu")
    states = [synthetic.generate_scenario("synthetic-val", k)[0] for k in range(2)]
    inputs = [evaluation.scenario_inputs(s, cfg) for s in states]
    stack = lambda *xs: np.stack([np.asarray(x) for x in xs])  # noqa: E731
    run = rollout.make_batched_rollout(
        evaluation.carplan_actor(cfg),
        rollout.RolloutConfig(agents="idm"),
        params_in_axes=(None, 0),
    )
    out = run(
        (params, jax.tree.map(stack, *inputs)),
        jax.tree.map(stack, *states),
        jax.random.split(jax.random.key(0), 2),
    )
    sim = out.final_state.sim_trajectory
    sdc = np.asarray(out.final_state.object_metadata.is_sdc)
    pick = lambda x: np.asarray(x)[sdc]  # noqa: E731  (2, T) per scene
    return {
        "sdc_trajectory": np.stack([pick(sim.x), pick(sim.y), pick(sim.yaw)], -1),
        "overlap": np.asarray(out.metrics.overlap),
        "offroad": np.asarray(out.metrics.offroad),
        "progress": np.asarray(out.metrics.progress),
    }


@pytest.fixture(scope="module")
def plans():
    return shipped_plans()


def test_the_shipped_checkpoints_plan_as_trained(plans):
    golden = dict(np.load(GOLDEN))
    assert sorted(plans) == sorted(golden)
    for key, want in golden.items():
        got = plans[key]
        assert got.shape == want.shape, key
        # Float rounding may differ between CPUs (vector widths); behaviour may not.
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4, err_msg=key)
        if key.endswith("/logits"):
            assert int(np.argmax(got)) == int(np.argmax(want)), key


def test_the_shipped_checkpoint_drives_as_trained():
    golden = dict(np.load(GOLDEN_ROLLOUTS))
    got = shipped_rollouts()
    assert sorted(got) == sorted(golden)
    for key, want in golden.items():
        if want.dtype == bool:
            np.testing.assert_array_equal(got[key], want, err_msg=key)
        else:  # 80 closed-loop steps may amplify a CPU's rounding a little
            np.testing.assert_allclose(got[key], want, rtol=0, atol=1e-3, err_msg=key)


if __name__ == "__main__":
    if "--write" in sys.argv:
        GOLDEN.parent.mkdir(exist_ok=True)
        np.savez_compressed(GOLDEN, **shipped_plans())
        np.savez_compressed(GOLDEN_ROLLOUTS, **shipped_rollouts())
        print(f"wrote {GOLDEN} and {GOLDEN_ROLLOUTS}")
