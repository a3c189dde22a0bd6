"""The shipped checkpoints plan as they did when they were trained.

Golden plans (the selected trajectory and every mode's logit) of both shipped
checkpoints on two hand-built scenes are stored in `golden/shipped_plans.npz`;
a change of the model code, of a config default or of the features that moves
them fails here. Regenerate only for a deliberate change of behaviour:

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

from carplan_jax import evaluate, features, policy, reference_lines  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
GOLDEN = pathlib.Path(__file__).parent / "golden" / "shipped_plans.npz"
CHECKPOINTS = ("carplan_cpu", "baseline_cpu")
SCENES = {"straight": {}, "rotated": {"yaw": 0.7, "offset": (30.0, -12.0)}}


def shipped_plans() -> dict[str, np.ndarray]:
    """`{f'{checkpoint}/{scene}/{trajectory|logits}': array}` of the plans."""
    out = {}
    for name in CHECKPOINTS:
        params, cfg = evaluate.load_checkpoint(ROOT / "checkpoints" / name)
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


if __name__ == "__main__":
    if "--write" in sys.argv:
        GOLDEN.parent.mkdir(exist_ok=True)
        np.savez_compressed(GOLDEN, **shipped_plans())
        print(f"wrote {GOLDEN}")
