"""The embedding boundary: params layout, jit / vmap / grad / scan, README use."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from carplan_jax import policy as P
from carplan_jax.training import losses as L


def _paths(tree):
    return [
        "/".join(str(k) for k in path)
        for path, _ in jax.tree_util.tree_leaves_with_path(tree)
    ]


def test_disp_head_not_in_policy_params(tiny_params, tiny_cfg):
    pol = _paths(tiny_params["policy"])
    assert not any("disp" in p.lower() or "predictor" in p.lower() for p in pol)
    assert tiny_params["disp_head"]  # the training params have it
    shapes = jax.eval_shape(lambda k: P.init(k, tiny_cfg), jax.random.key(0))
    assert jax.tree.structure(shapes) == jax.tree.structure(tiny_params["policy"])


def test_readme_snippet_runs(tiny_cfg):
    # The README example, on the tiny config and a hand-built scene.
    import scenes

    from carplan_jax import policy
    from carplan_jax.features import reference_lines

    cfg = tiny_cfg
    state = scenes.make_scene()  # any unbatched waymax_lite SimulatorState
    lines = reference_lines.build_reference_lines(state, cfg.features)  # host, once
    params = jax.jit(policy.init, static_argnums=1)(jax.random.key(0), cfg)
    plan_fn = jax.jit(lambda p, s, r: policy.policy(p, s, r, cfg))
    traj = plan_fn(params, state, lines)  # (80, 5) x, y, yaw, vx, vy in AV frame
    assert traj.shape == (80, 5)
    world = policy.to_global(traj, state)
    assert world.shape == (80, 5)
    assert bool(jnp.isfinite(world).all())


def test_vmap_scan_grad(tiny_params, tiny_cfg, scene, scene_lines):
    params = tiny_params["policy"]
    st = scene.replace(sim_trajectory=scene.log_trajectory)  # log as the sim
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), st)
    lines = jax.tree.map(lambda x: jnp.stack([x, x]), scene_lines)

    @jax.jit
    def rollout(p, states, rls):
        def step(carry, t):
            s = states.replace(timestep=jnp.full((2,), t, jnp.int32))
            traj = jax.vmap(lambda a, b: P.policy(p, a, b, tiny_cfg))(s, rls)
            return carry + traj[:, 0, 0].sum(), traj[:, 0]

        return jax.lax.scan(step, jnp.zeros(()), jnp.arange(10, 13))

    total, firsts = rollout(params, batch, lines)
    assert firsts.shape == (3, 2, 5)
    np.testing.assert_allclose(firsts[:, 0], firsts[:, 1], atol=1e-5)
    # Batched leading dims are accepted directly, and match vmap.
    direct = jax.jit(lambda p, s, r: P.policy(p, s, r, tiny_cfg))(
        params, st.replace(timestep=jnp.asarray(10)), scene_lines
    )
    np.testing.assert_allclose(direct[0], firsts[0, 0], atol=1e-4)
    g = jax.jit(
        jax.grad(lambda p: P.policy(p, st, scene_lines, tiny_cfg)[:, :2].sum())
    )(params)
    norms = [float(jnp.abs(x).sum()) for x in jax.tree.leaves(g)]
    assert all(np.isfinite(norms)) and max(norms) > 0


def test_gradient_steps_reduce_loss(tiny_params, tiny_item, tiny_cfg):
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), tiny_item)
    tx = optax.adam(3e-3)

    @jax.jit
    def step(params, opt, key):
        (loss, m), g = jax.value_and_grad(
            lambda p: L.compute_loss(p, batch, key, tiny_cfg, deterministic=True),
            has_aux=True,
        )(params)
        up, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, up), opt, loss, m

    params, opt = tiny_params, tx.init(tiny_params)
    losses = []
    for i in range(8):
        params, opt, loss, m = step(params, opt, jax.random.key(i))
        losses.append(float(loss))
    assert all(b < a for a, b in zip(losses, losses[1:], strict=False)), losses
    assert losses[-1] < losses[0] - 1.0, losses
    for key in ("reg", "cls", "ref_free", "disp", "bal", "pred", "plan_ade"):
        assert np.isfinite(float(m[key]))
    assert float(m["disp"]) > 0 and float(m["bal"]) > 0


def test_forecast_agents_is_the_prediction_head_in_the_av_frame(
    tiny_params, tiny_cfg, scene, scene_lines
):
    from carplan_jax import features as F

    st = scene.replace(sim_trajectory=scene.log_trajectory, timestep=jnp.asarray(10))
    feats = F.build_features(st, scene_lines, tiny_cfg.features)

    @jax.jit
    def go(pred_params, f):
        _, extras = P.apply_net(tiny_params["policy"], f, tiny_cfg)
        return P.forecast_agents(pred_params, extras, f, tiny_cfg)

    out = go(tiny_params["predictor"], feats)
    n_a = feats.agent_pos.shape[0]
    assert out.shape == (n_a, tiny_cfg.model.num_future, 5)
    # A head that predicts no motion, heading +x and no velocity leaves every
    # agent at its current position (offsets are from it).
    zero = jax.tree.map(jnp.zeros_like, tiny_params["predictor"])
    bias = zero["mlp"]
    last = sorted(k for k in bias if k.startswith("Dense") or k.startswith("out"))[-1]
    b = np.zeros(bias[last]["bias"].shape, np.float32).reshape(-1, 6)
    b[:, 2] = 1.0  # cos = 1, sin = 0
    bias[last]["bias"] = jnp.asarray(b.reshape(-1))
    still = go(zero, feats)
    np.testing.assert_allclose(
        still[..., :2],
        np.broadcast_to(feats.agent_pos[:, -1, None], still[..., :2].shape),
    )
    np.testing.assert_allclose(still[..., 2:], 0.0)
    # Batched leading dims are accepted.
    two = jax.tree.map(lambda x: jnp.stack([x, x]), feats)
    np.testing.assert_allclose(go(tiny_params["predictor"], two)[1], out, atol=1e-5)
