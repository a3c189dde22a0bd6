"""Hand-built cases with known answers for routing, losses, selection and metrics.

These pin values (not only shapes): each would fail if the formula it checks
were changed (see bench/mutation_check.py, which applies such changes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import config as C
from carplan_jax import policy as P
from carplan_jax import types
from carplan_jax.model import layers, moe
from carplan_jax.training import losses as L
from carplan_jax.training import task

# ------------------------------------------------------------------ MoE routing

GATE_LOGITS = jnp.array([[2.0, 0.0, 1.0, -1.0], [0.0, 3.0, 0.5, 0.5]])


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def test_route_weights_are_renormalised_softmax_scores():
    s = _softmax(np.asarray(GATE_LOGITS))
    probs, w, idx, sel = moe.route(GATE_LOGITS, 2, True)
    np.testing.assert_allclose(probs, s, rtol=1e-6)
    np.testing.assert_array_equal(idx, [[0, 2], [1, 2]])  # ties: lower index
    expect = np.stack([s[0, [0, 2]], s[1, [1, 2]]])
    expect = expect / expect.sum(-1, keepdims=True)
    np.testing.assert_allclose(w, expect, rtol=1e-6)
    assert not np.allclose(expect, 0.5)  # separates from a flat 1/K
    np.testing.assert_array_equal(
        sel, [[True, False, True, False], [False, True, True, False]]
    )


def test_route_without_renormalisation_keeps_raw_scores():
    s = _softmax(np.asarray(GATE_LOGITS))
    _, w, idx, _ = moe.route(GATE_LOGITS, 2, False)
    np.testing.assert_allclose(w, np.take_along_axis(s, np.asarray(idx), -1), rtol=1e-6)
    assert (np.asarray(w).sum(-1) < 0.99).all()  # not renormalised
    _, w1, idx1, _ = moe.route(GATE_LOGITS, 1, True)
    np.testing.assert_allclose(w1, 1.0)
    np.testing.assert_array_equal(idx1[:, 0], [0, 1])


def test_moe_output_is_weighted_sum_of_chosen_experts():
    e, k, d, hid = 4, 2, 3, 5
    layer = moe.MoEFFN(dim=d, num_experts=e, top_k=k, num_shared=1, expert_hidden=hid)
    h = jax.random.normal(jax.random.key(1), (6, d))
    u = jax.random.normal(jax.random.key(2), (6, d))
    params = layer.init(jax.random.key(3), h, u)["params"]
    y, probs, sel = layer.apply({"params": params}, h, u)
    outs = moe.RoutedExperts(e, hid, d).apply({"params": params["routed"]}, h)
    shared = layers.SwiGLU(hid, d).apply({"params": params["shared"]}, h)
    s = np.asarray(probs)
    idx = np.argsort(-s, -1)[:, :k]
    w = np.take_along_axis(s, idx, -1)
    w = w / w.sum(-1, keepdims=True)
    picked = np.take_along_axis(np.asarray(outs), idx[..., None], 1)
    expect = (w[..., None] * picked).sum(1) + np.asarray(shared)
    np.testing.assert_allclose(y, expect, rtol=1e-4, atol=1e-5)


def test_balance_loss_masked_tokens_ignored_by_both_terms():
    e, k = 4, 1
    # Valid tokens: both pick expert 0 with score 0.7. The masked tokens put all
    # their probability on expert 3, which the valid tokens never select.
    valid_p = np.tile([0.7, 0.1, 0.1, 0.1], (2, 1))
    masked_p = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    probs = jnp.asarray(np.concatenate([valid_p, masked_p]), jnp.float32)
    sel = np.zeros((4, e), bool)
    sel[:2, 0] = True
    sel[2:, 3] = True
    valid = jnp.array([True, True, False, False])
    # f = (E / (K T)) * counts = (4, 0, 0, 0); P = (0.7, 0.1, 0.1, 0.1) -> 2.8.
    np.testing.assert_allclose(moe.balance_loss(probs, sel, valid, k), 2.8, rtol=1e-6)
    # Pooled over leading dims: a (2, 2) layout gives the same value.
    got = moe.balance_loss(
        probs.reshape(2, 2, e), sel.reshape(2, 2, e), valid.reshape(2, 2), k
    )
    np.testing.assert_allclose(got, 2.8, rtol=1e-6)


# ------------------------------------------------------------------ plan loss

WEIGHTS = [
    "loss.w_reg=0.3",
    "loss.w_cls=1.7",
    "loss.w_ref_free=0.6",
    "loss.w_disp=2.5",
    "loss.bal_alpha=0.05",
    "loss.w_pred=0.9",
]
# metric name -> weight field (None: the term is reported with its alpha applied).
TERMS = {
    "reg": "w_reg",
    "cls": "w_cls",
    "ref_free": "w_ref_free",
    "disp": "w_disp",
    "bal": None,
    "z": None,
    "pred": "w_pred",
    "drivable": "w_drivable",
}


@pytest.fixture(scope="module")
def weighted_cfg(tiny_cfg):
    return C.override(tiny_cfg, WEIGHTS)


@pytest.fixture(scope="module")
def fake_loss(weighted_cfg):
    """`compute_loss` (jitted once) with hand-made network outputs.

    `fn(params, batch, traj_raw, ref_free_raw, logits, router_probs,
    router_selected)`: the policy network runs, then these replace its outputs.
    """
    real = P.apply_net
    held = {}

    def fake(params, features, config, **kw):
        out, ex = real(params, features, config, **kw)
        out = out.replace(
            logits=held["logits"],
            router_probs=held["probs"],
            router_selected=held["sel"],
        )
        return out, ex.replace(traj_raw=held["raw"], ref_free_raw=held["rf"])

    @jax.jit
    def fn(params, batch, raw, rf, logits, probs, sel):
        held.update(raw=raw, rf=rf, logits=logits, probs=probs, sel=sel)
        # Patched while tracing only: other tests see the real network.
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(P, "apply_net", fake)
            return L.compute_loss(
                params, batch, jax.random.key(0), weighted_cfg, deterministic=True
            )

    return fn


def _batch(item, s_star):
    tg = item.targets
    proj = jnp.array([[s_star, 0.2], [1e9, 1e9]])
    item = item.replace(targets=tg.replace(ref_projection=proj))
    return jax.tree.map(lambda x: x[None], item)


def test_target_mode_bins_are_line_length_over_modes(tiny_item, tiny_cfg):
    # tiny: 12 points x 4 m = 48 m, 3 modes -> bins [0, 16), [16, 32), [32, 48).
    cases = ((-3.0, 0), (15.9, 0), (16.1, 1), (30.0, 1), (31.9, 1), (32.1, 2))
    for s_star, k in cases + ((100.0, 2),):
        batch = _batch(tiny_item, s_star)
        _, k_star, _ = L.target_mode(batch.targets, batch.features, tiny_cfg)
        assert int(k_star[0]) == k, (s_star, int(k_star[0]), k)


def _collapsed_router(cfg):
    """Every query puts 0.5 on experts 0 and 1 and selects them."""
    m, fc = cfg.model, cfg.features
    shape = (1, m.num_moe_layers, fc.num_ref_lines, m.num_modes, m.num_experts)
    probs = jnp.zeros(shape).at[..., :2].set(0.5)
    return probs, probs > 0


LOGITS = jnp.array([[[0.5, 1.0, -0.3], [-1e9, -1e9, -1e9]]])


def test_plan_loss_regresses_exactly_the_target_mode(
    fake_loss, tiny_params, tiny_item, weighted_cfg
):
    cfg = weighted_cfg
    batch = _batch(tiny_item, 40.0)  # 48 m line, 3 modes -> k* = 2, r* = 0
    r_star, k_star, has = L.target_mode(batch.targets, batch.features, cfg)
    assert (int(r_star[0]), int(k_star[0]), bool(has[0])) == (0, 2, True)
    gt = L.to_raw(batch.targets.av_future)  # (1, T, 6)
    r, k = cfg.features.num_ref_lines, cfg.model.num_modes
    exact = jnp.broadcast_to(gt[:, None, None], (1, r, k) + gt.shape[1:])
    probs, sel = _collapsed_router(cfg)
    # Every candidate is off by 0.4 per coordinate, except the target mode.
    raw = (exact + 0.4).at[:, 0, 2].set(gt)
    loss, m = fake_loss(tiny_params, batch, raw, gt + 0.4, LOGITS, probs, sel)
    assert float(m["reg"]) == pytest.approx(0.0, abs=1e-6)
    # Fallback off by 0.4 on 6 coordinates: 6 x 0.5 x 0.16 = 0.48.
    assert float(m["ref_free"]) == pytest.approx(0.48, rel=1e-4)
    # Cross-entropy towards label r* K + k* = 2 of the valid line's logits.
    lp = jax.nn.log_softmax(jnp.array([0.5, 1.0, -0.3]))
    assert float(m["cls"]) == pytest.approx(-float(lp[2]), rel=1e-5)
    # Collapsed routing: E / K per layer, times alpha, summed over layers.
    e_over_k = cfg.model.num_experts / cfg.model.num_routed_active
    bal = cfg.loss.bal_alpha * cfg.model.num_moe_layers * e_over_k
    assert float(m["bal"]) == pytest.approx(bal, rel=1e-5)
    # The total is the weighted sum of the reported terms.
    assert set(TERMS) >= {n for n in m if n in TERMS}
    expect = sum(
        float(m[n]) * (1.0 if w is None else getattr(cfg.loss, w))
        for n, w in TERMS.items()
        if n in m
    )
    assert float(m["disp"]) > 0 and float(m["pred"]) > 0
    assert float(loss) == pytest.approx(expect, rel=1e-5)
    assert float(m["loss"]) == pytest.approx(float(loss), rel=1e-6)

    # Now the target mode is off by 0.4 and the others are exact.
    raw = exact.at[:, 0, 2].add(0.4)
    _, m = fake_loss(tiny_params, batch, raw, gt, LOGITS, probs, sel)
    assert float(m["reg"]) == pytest.approx(0.48, rel=1e-4)
    assert float(m["ref_free"]) == pytest.approx(0.0, abs=1e-6)


def test_plan_loss_masks_invalid_future_steps(
    fake_loss, tiny_params, tiny_item, weighted_cfg
):
    batch = _batch(tiny_item, 40.0)
    tg = batch.targets
    valid = jnp.arange(tg.av_future_valid.shape[-1]) < 20
    batch = batch.replace(targets=tg.replace(av_future_valid=valid[None]))
    gt = L.to_raw(tg.av_future)
    r, k = weighted_cfg.features.num_ref_lines, weighted_cfg.model.num_modes
    # Off by 0.4 on the valid steps, by 100 on the invalid ones.
    off = jnp.where(valid[:, None], 0.4, 100.0)
    raw = jnp.broadcast_to((gt + off)[:, None, None], (1, r, k) + gt.shape[1:])
    probs, sel = _collapsed_router(weighted_cfg)
    _, m = fake_loss(tiny_params, batch, raw, gt + off, LOGITS, probs, sel)
    assert float(m["reg"]) == pytest.approx(0.48, rel=1e-4)
    assert float(m["ref_free"]) == pytest.approx(0.48, rel=1e-4)


# ------------------------------------------------------------------ select / to_global


def _output(has_reference=True, best=(1, 2)):
    r, k, t = 2, 3, 4
    vals = jnp.arange(r * k, dtype=jnp.float32).reshape(r, k)  # r * K + k
    traj = jnp.broadcast_to(vals[:, :, None, None], (r, k, t, 5))
    logits = jnp.zeros((r, k)).at[best].set(5.0).at[0, 0].set(1.0)
    return types.PlannerOutput(
        trajectories=traj,
        logits=logits,
        mode_valid=jnp.ones((r, k), bool),
        ref_free=jnp.full((t, 5), -7.0),
        has_reference=jnp.asarray(has_reference),
        router_probs=jnp.zeros((1, r, k, 2)),
        router_selected=jnp.zeros((1, r, k, 2), bool),
    )


def test_select_takes_the_best_scored_candidate():
    np.testing.assert_array_equal(P.select(_output(best=(1, 2))), 5.0)
    np.testing.assert_array_equal(P.select(_output(best=(1, 0))), 3.0)
    np.testing.assert_array_equal(P.select(_output(best=(0, 1))), 1.0)
    np.testing.assert_array_equal(P.select(_output(False)), -7.0)
    # Batched: each sample keeps its own choice.
    both = jax.tree.map(
        lambda a, b: jnp.stack([a, b]), _output(best=(0, 2)), _output(False)
    )
    got = np.asarray(P.select(both))
    assert got.shape == (2, 4, 5)
    np.testing.assert_array_equal(got[0], 2.0)
    np.testing.assert_array_equal(got[1], -7.0)


def test_to_global_values(scene):
    sdc = int(scene.object_metadata.sdc_index)
    t = 12
    tr = scene.sim_trajectory
    tr = tr.replace(
        x=tr.x.at[sdc, t].set(100.0),
        y=tr.y.at[sdc, t].set(-20.0),
        yaw=tr.yaw.at[sdc, t].set(np.pi / 2),
    )
    st = scene.replace(sim_trajectory=tr, timestep=jnp.asarray(t, jnp.int32))
    plan = jnp.array([[1.0, 0.0, 0.0, 2.0, 0.0], [3.0, -1.0, 3.0, 0.0, 1.0]])
    got = np.asarray(P.to_global(plan, st))
    # Yaw pi/2: AV-frame +x is global +y, AV-frame +y is global -x.
    np.testing.assert_allclose(got[0], [100.0, -19.0, np.pi / 2, 0.0, 2.0], atol=1e-5)
    wrapped = 3.0 + np.pi / 2 - 2 * np.pi
    np.testing.assert_allclose(got[1], [101.0, -17.0, wrapped, -1.0, 0.0], atol=1e-5)
    # Batched states: each plan uses its own state's pose.
    st2 = jax.tree.map(lambda a, b: jnp.stack([a, b]), st, scene)
    got2 = np.asarray(P.to_global(jnp.stack([plan, plan]), st2))
    np.testing.assert_allclose(got2[0], got, atol=1e-5)
    assert not np.allclose(got2[1], got, atol=1e-2)


# ------------------------------------------------------------------ open-loop metrics


def test_open_loop_metrics_on_hand_made_plans(tiny_params, tiny_item, tiny_cfg):
    # Sample 0: k* = 2 and the best score is (0, 2); sample 1: k* = 0 but the
    # best score is (0, 1), and its future is valid only for 30 steps.
    b0, b1 = _batch(tiny_item, 40.0), _batch(tiny_item, 5.0)
    batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), b0, b1)
    tg = batch.targets
    t = tg.av_future.shape[1]
    valid = tg.av_future_valid.at[1, 30:].set(False)
    batch = batch.replace(targets=tg.replace(av_future_valid=valid))
    steps = jnp.arange(1, t + 1, dtype=jnp.float32)
    logits = jnp.array([[[0.0, 1.0, 3.0], [-1e9] * 3], [[0.0, 3.0, 1.0], [-1e9] * 3]])
    # Candidate (r, k) is displaced sideways by (k + 1) * 0.1 * step.
    lateral = (jnp.arange(3.0) + 1)[:, None] * 0.1 * steps  # (K, T)
    r = tiny_cfg.features.num_ref_lines
    traj = jnp.broadcast_to(tg.av_future[:, None, None], (2, r, 3, t, 5))
    traj = traj.at[..., 1].add(jnp.broadcast_to(lateral, (2, r, 3, t)))
    real = P.apply_net

    def fake(params, features, config, **kw):
        out, ex = real(params, features, config, **kw)
        return out.replace(trajectories=traj, logits=logits), ex

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(P, "apply_net", fake)
        m = jax.jit(lambda p, b: task.open_loop_metrics(p, b, tiny_cfg))(
            tiny_params, batch
        )
    # Sample 0 selects k = 2: error 0.3 * step over 80 steps.
    ade0, fde0 = 0.3 * float(steps.mean()), 0.3 * t
    # Sample 1 selects k = 1: error 0.2 * step over its 30 valid steps.
    ade1, fde1 = 0.2 * 15.5, 0.2 * 30
    np.testing.assert_allclose(m["ade"][0], [ade0, ade1], rtol=1e-4)
    np.testing.assert_allclose(m["fde"][0], [fde0, fde1], rtol=1e-4)
    min_ade = [0.1 * float(steps.mean()), 0.1 * 15.5]
    np.testing.assert_allclose(m["min_ade"][0], min_ade, rtol=1e-4)
    np.testing.assert_array_equal(m["score_acc"][0], [1.0, 0.0])
    np.testing.assert_array_equal(m["score_acc"][1], [1.0, 1.0])
    np.testing.assert_array_equal(m["ade"][1], [1.0, 1.0])
