"""Model invariances, masking, MoE top-K semantics and the balance loss."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import features as F
from carplan_jax import policy as P
from carplan_jax.model import layers, moe


@pytest.fixture(scope="module")
def plan_fn(tiny_cfg):
    return jax.jit(lambda p, f: P.plan(p, f, tiny_cfg))


def _close(a, b, atol=1e-4):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=1e-4)


def test_output_shapes(plan_fn, tiny_params, tiny_item, tiny_cfg):
    m, fc = tiny_cfg.model, tiny_cfg.features
    out = plan_fn(tiny_params["policy"], tiny_item.features)
    r, k, t = fc.num_ref_lines, m.num_modes, m.num_future
    assert out.trajectories.shape == (r, k, t, 5)
    assert out.logits.shape == (r, k)
    assert out.ref_free.shape == (t, 5)
    assert out.router_probs.shape == (m.num_moe_layers, r, k, m.num_experts)
    assert bool(out.has_reference)
    # The invalid second line's candidates are masked.
    assert bool((out.logits[1] < -1e8).all()) and bool((out.logits[0] > -1e8).all())


def test_permutation_invariance(plan_fn, tiny_params, tiny_item):
    f = tiny_item.features
    pa = jnp.array([2, 0, 3, 1])
    pm = jnp.array([5, 3, 7, 0, 1, 6, 2, 4])
    g = f.replace(
        **{
            k: getattr(f, k)[pa]
            for k in ("agent_pos", "agent_heading", "agent_vel", "agent_size")
            + ("agent_valid", "agent_type", "agent_index")
        },
        **{
            k: getattr(f, k)[pm]
            for k in ("map_pos", "map_vec", "map_valid", "map_type", "map_center")
            + ("map_tl", "map_on_route")
        },
    )
    _close(plan_fn(tiny_params["policy"], f), plan_fn(tiny_params["policy"], g))


def _pad(x, n, junk):
    pad = jnp.full((n,) + x.shape[1:], junk, x.dtype)
    return jnp.concatenate([x, pad], 0)


def test_padding_invariance(plan_fn, tiny_params, tiny_item):
    """Extra padded agent / map / line slots full of junk change nothing."""
    f = tiny_item.features
    g = f
    for k in ("agent_pos", "agent_heading", "agent_vel", "agent_size", "agent_type"):
        g = g.replace(**{k: _pad(getattr(g, k), 3, 7)})
    g = g.replace(agent_valid=_pad(f.agent_valid, 3, False))
    g = g.replace(agent_index=_pad(f.agent_index, 3, -1))
    for k in ("map_pos", "map_vec", "map_type", "map_center", "map_tl"):
        g = g.replace(**{k: _pad(getattr(g, k), 2, 3)})
    g = g.replace(map_on_route=_pad(f.map_on_route, 2, True))
    g = g.replace(map_valid=_pad(f.map_valid, 2, False))
    # Padded points inside a valid piece are ignored too.
    g = g.replace(
        map_valid=g.map_valid.at[0, -1].set(False),
        map_pos=g.map_pos.at[0, -1].set(55.0),
    )
    f2 = f.replace(
        map_valid=f.map_valid.at[0, -1].set(False),
        map_pos=f.map_pos.at[0, -1].set(-9.0),
    )
    a = plan_fn(tiny_params["policy"], f2)
    b = plan_fn(tiny_params["policy"], g)
    _close(a, b)


def test_empty_scene_no_nan(plan_fn, tiny_params, tiny_cfg):
    f = F.dummy_features(tiny_cfg.features)
    out = plan_fn(tiny_params["policy"], f)
    for x in jax.tree.leaves(out):
        assert bool(jnp.isfinite(jnp.asarray(x, jnp.float32)).all())
    assert not bool(out.has_reference)
    np.testing.assert_allclose(P.select(out), out.ref_free)


@pytest.mark.parametrize("fill_padding", [False, True])
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_points_encoder_is_the_concat_pointnet(batch, fill_padding):
    """The composed per-point projection is PLUTO's PointNet written out: Dense
    -> LN -> ReLU -> Dense, masked max, Dense of [point ; pooled] -> LN -> ReLU
    -> Dense, masked max (same params, same values; gradients too), also when
    padded points are filled with the first valid point and pooled plain."""
    ks = jax.random.split(jax.random.key(0), 4)
    x = 3.0 * jax.random.normal(ks[0], (*batch, 6, 7, 5))
    mask = jax.random.bernoulli(ks[1], 0.6, (*batch, 6, 7)).at[..., 0, :].set(False)
    # A set whose first point is padded, and one with a single valid point.
    mask = mask.at[..., 1, :].set(jnp.arange(7) >= 3)
    mask = mask.at[..., 2, :].set(jnp.arange(7) == 5)
    enc = layers.PointsEncoder(16, hidden=8, fill_padding=fill_padding)
    params = enc.init(ks[2], x, mask)["params"]
    # Non-zero biases and LN params, so every term is exercised.
    leaves, tree = jax.tree.flatten(params)
    noise = jax.random.split(ks[3], len(leaves))
    params = jax.tree.unflatten(
        tree,
        [
            a + 0.3 * jax.random.normal(k, a.shape)
            for a, k in zip(leaves, noise, strict=True)
        ],
    )

    def ln(h, p):
        mu = h.mean(-1, keepdims=True)
        var = ((h - mu) ** 2).mean(-1, keepdims=True)
        return (h - mu) / jnp.sqrt(var + layers.LN_EPS) * p["scale"] + p["bias"]

    def pool(h):
        m = mask[..., None]
        out = jnp.where(m, h, -jnp.inf).max(-2)
        return jnp.where(m.any(-2), out, 0.0)

    def reference(p):
        lin = lambda h, q: h @ q["kernel"] + q.get("bias", 0.0)  # noqa: E731
        h = lin(jax.nn.relu(ln(lin(x, p["Dense_0"]), p["LayerNorm_0"])), p["Dense_1"])
        pooled = jnp.broadcast_to(pool(h)[..., None, :], h.shape)
        w = jnp.concatenate([p["point_proj"]["kernel"], p["pool_proj"]["kernel"]], 0)
        h = jnp.concatenate([h, pooled], -1) @ w + p["point_proj"]["bias"]
        return pool(lin(jax.nn.relu(ln(h, p["LayerNorm_1"])), p["Dense_2"]))

    got = enc.apply({"params": params}, x, mask)
    want = reference(params)
    assert got.shape == (*batch, 6, 16)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(got[..., 0, :]).max()) == 0.0  # an all-padded set gives 0
    g_got = jax.grad(lambda p: (enc.apply({"params": p}, x, mask) ** 2).sum())(params)
    g_want = jax.grad(lambda p: (reference(p) ** 2).sum())(params)
    _close(g_got, g_want, atol=1e-3)


def test_route_top_k():
    logits = jax.random.normal(jax.random.key(0), (6, 8))
    for k in (1, 2, 4, 8):
        probs, w, idx, sel = moe.route(logits, k, True)
        assert w.shape == (6, k)
        assert (np.asarray(sel).sum(-1) == k).all()
        np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-5)
        np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
        # The selected experts are the K most probable.
        kth = np.sort(np.asarray(probs), -1)[:, -k]
        assert (np.asarray(probs)[np.asarray(sel)].reshape(6, k).min(-1) >= kth).all()


def test_moe_uses_exactly_top_k_and_shared():
    layer = moe.MoEFFN(dim=4, num_experts=4, top_k=2, num_shared=1, expert_hidden=3)
    h = jax.random.normal(jax.random.key(1), (5, 4))
    u = jax.random.normal(jax.random.key(2), (5, 4))
    params = layer.init(jax.random.key(3), h, u)["params"]
    y, probs, sel = layer.apply({"params": params}, h, u)
    sel = np.asarray(sel)
    assert (sel.sum(-1) == 2).all()
    routed = params["routed"]["experts"]

    def perturb_expert(e):
        p = jax.tree.map(lambda x: x, params)
        p["routed"]["experts"] = jax.tree.map(lambda w: w.at[e].add(1.0), routed)
        return layer.apply({"params": p}, h, u)[0]

    for e in range(4):
        changed = np.abs(np.asarray(perturb_expert(e) - y)).max(-1) > 1e-6
        np.testing.assert_array_equal(changed, sel[:, e])  # only where selected
    p = dict(params)
    p["shared"] = jax.tree.map(lambda w: w + 1.0, params["shared"])
    y2 = layer.apply({"params": p}, h, u)[0]
    assert (np.abs(np.asarray(y2 - y)).max(-1) > 1e-6).all()  # always used


def test_balance_loss_values():
    e, k, t = 8, 2, 16
    uniform = jnp.full((t, e), 1.0 / e)
    # Balanced selection: token i picks experts (2i, 2i+1) mod e.
    sel = np.zeros((t, e), bool)
    for i in range(t):
        sel[i, (2 * i) % e] = sel[i, (2 * i + 1) % e] = True
    valid = jnp.ones((t,), bool)
    np.testing.assert_allclose(moe.balance_loss(uniform, sel, valid, k), 1.0, rtol=1e-6)
    collapsed = jnp.zeros((t, e)).at[:, :2].set(0.5)
    sel_c = np.zeros((t, e), bool)
    sel_c[:, :2] = True
    np.testing.assert_allclose(
        moe.balance_loss(collapsed, sel_c, valid, k), e / k, rtol=1e-6
    )
    # Invalid tokens are ignored; no valid token gives 0.
    mixed = jnp.concatenate([uniform, collapsed])
    sel_m = np.concatenate([sel, sel_c])
    v = jnp.concatenate([valid, jnp.zeros((t,), bool)])
    np.testing.assert_allclose(moe.balance_loss(mixed, sel_m, v, k), 1.0, rtol=1e-6)
    assert float(moe.balance_loss(mixed, sel_m, v & False, k)) == 0.0


@pytest.mark.parametrize(
    "overrides",
    [
        ["model.use_sse=false"],
        ["model.router=mlp", "model.top_k=all", "model.num_shared_experts=0"],
    ],
)
def test_ablation_variants_run(tiny_cfg, tiny_item, overrides):
    from carplan_jax import config as C

    cfg = C.override(tiny_cfg, overrides)
    params = jax.jit(P.init, static_argnums=1)(jax.random.key(0), cfg)
    out = jax.jit(lambda p, f: P.plan(p, f, cfg))(params, tiny_item.features)
    assert out.router_probs.shape[0] == cfg.model.num_moe_layers
    assert bool(jnp.isfinite(out.trajectories).all())
    if cfg.model.num_moe_layers:
        k = cfg.model.num_routed_active
        assert (np.asarray(out.router_selected).sum(-1) == k).all()
