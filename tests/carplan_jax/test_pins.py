"""Value tests pinning behaviours that nothing else checks: the wrap of agents'
relative headings in the features and the balance loss's gradient with respect
to the router logits (unit and through the whole loss)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scenes

from carplan_jax import features as F
from carplan_jax.features import reference_lines as RL
from carplan_jax.model import moe
from carplan_jax.training import losses as L

_feats = jax.jit(F.build_features, static_argnums=2)


def _with_yaws(state, av_yaw: float, agent_yaw: float, agent: int = 1):
    """`state` with the AV's and one agent's yaw set at every step (sim and log)."""

    def set_yaw(traj):
        yaw = np.array(traj.yaw)
        yaw[0] = av_yaw
        yaw[agent] = agent_yaw
        return traj.replace(yaw=np.where(np.asarray(traj.valid), yaw, -1.0))

    return state.replace(
        sim_trajectory=set_yaw(state.sim_trajectory),
        log_trajectory=set_yaw(state.log_trajectory),
    )


def _agent_heading(state, cfg, agent: int = 1):
    f = _feats(state, RL.build_reference_lines(state, cfg.features), cfg.features)
    row = int(np.nonzero(np.asarray(f.agent_index) == agent)[0][0])
    valid = np.asarray(f.agent_valid[row])
    assert valid.sum() >= 2
    return np.asarray(f.agent_heading[row])[valid]


def test_relative_heading_across_pi_is_wrapped(tiny_cfg):
    # AV at +3.0 rad, agent at -3.0 rad: 0.283 rad to the AV's left, not -6.0.
    base = scenes.make_scene(yaw=3.0)
    got = _agent_heading(_with_yaws(base, 3.0, -3.0), tiny_cfg)
    np.testing.assert_allclose(got, 2 * np.pi - 6.0, atol=1e-5)
    # And the other way round: AV at -3.0, agent at +3.0 -> -0.283.
    base = scenes.make_scene(yaw=-3.0)
    got = _agent_heading(_with_yaws(base, -3.0, 3.0), tiny_cfg)
    np.testing.assert_allclose(got, 6.0 - 2 * np.pi, atol=1e-5)
    # Inside (-pi, pi) nothing changes.
    got = _agent_heading(_with_yaws(scenes.make_scene(), 0.0, 0.5), tiny_cfg)
    np.testing.assert_allclose(got, 0.5, atol=1e-6)


def _balance_from_logits(logits, selected, valid, top_k):
    return moe.balance_loss(jax.nn.softmax(logits, -1), selected, valid, top_k)


def test_balance_loss_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    t, e, k = 6, 5, 2
    logits = jnp.asarray(rng.normal(size=(t, e)) * 1.5, jnp.float32)
    # The top-K set is a constant of the loss (it carries no gradient).
    selected = jax.nn.one_hot(jnp.argsort(-logits, -1)[:, :k], e).sum(-2) > 0
    valid = jnp.asarray([True, True, True, True, False, True])
    fn = lambda z: _balance_from_logits(z, selected, valid, k)  # noqa: E731
    grad = np.asarray(jax.grad(fn)(logits), np.float64)
    assert np.abs(grad).max() > 1e-2  # a real gradient, not a stopped one
    eps = 1e-2
    numeric = np.zeros((t, e))
    for i in range(t):
        for j in range(e):
            d = jnp.zeros((t, e)).at[i, j].set(eps)
            numeric[i, j] = (float(fn(logits + d)) - float(fn(logits - d))) / (2 * eps)
    np.testing.assert_allclose(grad, numeric, atol=2e-4)
    # The masked token gets no gradient.
    np.testing.assert_array_equal(grad[4], 0.0)


def test_balance_term_of_the_loss_trains_the_router(tiny_params, tiny_item, tiny_cfg):
    batch = jax.tree.map(lambda x: x[None], tiny_item)

    def bal(params):
        _, m = L.compute_loss(
            params, batch, jax.random.key(0), tiny_cfg, deterministic=True
        )
        return m["bal"]

    grads = jax.jit(jax.grad(bal))(tiny_params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    gates = [
        (jax.tree_util.keystr(p), g)
        for p, g in flat
        if "gate" in jax.tree_util.keystr(p)
    ]
    assert gates, "the tiny model has no router gate"
    norm = float(sum(jnp.sum(g**2) for _, g in gates)) ** 0.5
    assert norm > 0.0
    # A finite difference along the gates' gradient (other parameters fixed)
    # agrees with its squared norm.
    only_gates = jax.tree_util.tree_map_with_path(
        lambda p, g: g if "gate" in jax.tree_util.keystr(p) else jnp.zeros_like(g),
        grads,
    )
    eps = 1e-1 / norm
    step = lambda s: jax.tree.map(  # noqa: E731
        lambda p, g: p + s * g, tiny_params, only_gates
    )
    bal_j = jax.jit(bal)
    fd = (float(bal_j(step(eps))) - float(bal_j(step(-eps)))) / (2 * eps)
    np.testing.assert_allclose(fd, norm**2, rtol=0.05)
