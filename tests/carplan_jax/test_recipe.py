"""The closed-loop training recipe: state perturbation, drivable-area cost, route
conditioning, reference-line crop on looping routes, router health terms."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import config, features, policy, types
from carplan_jax.features import build as feature_build
from carplan_jax.model import moe
from carplan_jax.training import augment, drivable, losses
from waymax_lite import datatypes

DT = datatypes.DT


@pytest.fixture(scope="module")
def tiny():
    return config.load_config("tiny")


# --------------------------------------------------------------------------
# Hand-built sample: AV at 10 m/s on a straight road along +x.


def _straight_sample(cfg, speed=10.0):
    fc = cfg.features
    t = np.arange(1, fc.num_future + 1) * DT
    fut = np.zeros((fc.num_future, 5), np.float32)
    fut[:, 0] = speed * t
    fut[:, 3] = speed
    feats = jax.tree.map(np.asarray, features.dummy_features(fc))
    feats = feats.replace(av_state=np.array([0, 0, 0, speed, 0, 0], np.float32))
    # one reference line along +x and one at y = 3.5
    q = fc.ref_points
    ref = np.zeros((fc.num_ref_lines, q, 2), np.float32)
    ref[0, :, 0] = np.arange(q) * fc.ref_spacing
    ref[1, :, 0] = np.arange(q) * fc.ref_spacing
    ref[1, :, 1] = 3.5
    vec = np.zeros_like(ref)
    vec[..., 0] = fc.ref_spacing
    feats = feats.replace(
        ref_pos=ref,
        ref_vec=vec,
        ref_valid=np.ones((fc.num_ref_lines, q), bool),
        ref_on_route=np.array([True] + [False] * (fc.num_ref_lines - 1)),
    )
    tg = jax.tree.map(np.asarray, features.dummy_targets(fc))
    tg = tg.replace(av_future=fut, av_future_valid=np.ones(fc.num_future, bool))
    tg = tg.replace(
        ref_projection=np.asarray(
            features.ref_projection(feats, fut, tg.av_future_valid, fc)
        )
    )
    return types.Batch(features=feats, targets=tg)


# --------------------------------------------------------------------------
# State perturbation.


def test_blend_starts_at_perturbed_state_and_rejoins_log(tiny):
    sample = _straight_sample(tiny)
    pose = jnp.array([0.5, -0.6, 0.2])
    new_speed = jnp.asarray(11.0)
    out = np.asarray(
        augment.blend_to_log(
            sample.targets.av_future,
            sample.targets.av_future_valid,
            jnp.asarray(10.0),
            pose,
            new_speed,
            horizon=3.0,
        )
    )
    log = sample.targets.av_future
    # starts at the perturbed pose, moving with the perturbed velocity
    v_new = 11.0 * np.array([np.cos(0.2), np.sin(0.2)])
    np.testing.assert_allclose(
        out[0, :2], np.array([0.5, -0.6]) + v_new * DT, atol=0.05
    )
    np.testing.assert_allclose(out[0, 3:5], v_new, atol=0.5)
    assert abs(out[0, 2] - 0.2) < 0.05
    # continuous: no step longer than the fastest speed allows
    steps = np.linalg.norm(np.diff(out[:, :2], axis=0), axis=-1)
    assert steps.max() < 1.3 * 11.0 * DT
    # rejoins the log exactly at the horizon (3 s = 30 steps) and stays on it
    np.testing.assert_allclose(out[29:], log[29:], atol=1e-5)
    assert np.abs(out[10, 1] - log[10, 1]) > 0.05  # but it is not the log before


def test_perturbation_zero_is_identity(tiny):
    sample = _straight_sample(tiny)
    out = augment.apply_perturbation(sample, jnp.zeros(3), 0.0, 0.0, 0.0, tiny)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(sample), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_perturb_prob_zero_gives_the_sample_bit_for_bit(tiny):
    sample = _straight_sample(tiny)
    batch = jax.tree.map(lambda x: np.stack([x, x]), sample)
    cfg0 = config.override(tiny, ["augment.perturb_prob=0.0"])
    out = augment.perturb_batch(batch, jax.random.key(0), cfg0)
    assert jax.tree.structure(out) == jax.tree.structure(batch)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(batch), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # the sampled path with the perturbation not drawn is identical as well
    one = augment.perturb_sample(sample, jax.random.key(3), cfg0)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(sample), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_perturbed_sample_is_seen_from_the_new_pose(tiny):
    sample = _straight_sample(tiny)
    pose = jnp.array([0.0, 1.0, 0.0])  # AV shifted 1 m to the left
    out = augment.apply_perturbation(sample, pose, 0.0, 0.0, 0.0, tiny)
    f = out.features
    # reference lines move 1 m to the right in the new frame
    np.testing.assert_allclose(np.asarray(f.ref_pos[0, :, 1]), -1.0, atol=1e-5)
    # the target starts at the AV (1 m left of the log) and returns to y = -1
    fut = np.asarray(out.targets.av_future)
    assert abs(fut[0, 1]) < 0.05 and abs(fut[-1, 1] + 1.0) < 1e-4
    # the target mode follows: line 0 is still the closest at the end
    s_d = np.asarray(out.targets.ref_projection)
    assert np.argmin(s_d[:, 1]) == 0


def test_perturb_batch_draws_per_sample_and_skips_slow_avs(tiny):
    cfg = config.override(tiny, ["augment.perturb_prob=1.0"])
    fast, slow = _straight_sample(tiny, 10.0), _straight_sample(tiny, 0.5)
    batch = jax.tree.map(lambda a, b: np.stack([a, a, b]), fast, slow)
    perturb = jax.jit(augment.perturb_batch, static_argnums=2)
    out = perturb(batch, jax.random.key(1), cfg)
    ref_y = np.asarray(out.features.ref_pos[:, 0, 0, 1])
    assert abs(ref_y[0]) > 1e-3 and abs(ref_y[1]) > 1e-3 and ref_y[0] != ref_y[1]
    assert ref_y[2] == 0.0  # below min_speed: unchanged


# --------------------------------------------------------------------------
# Drivable-area cost on a hand-built road: edges at y = +-5, drivable between.


def _road(n=200):
    x = np.linspace(-20, 120, n // 2).astype(np.float32)
    top = np.stack([x[::-1], np.full_like(x, 5.0)], -1)  # drivable on its left
    bot = np.stack([x, np.full_like(x, -5.0)], -1)
    xy = np.concatenate([top, bot])
    d = np.concatenate(
        [np.tile([[-1.0, 0.0]], (n // 2, 1)), np.tile([[1.0, 0.0]], (n // 2, 1))]
    ).astype(np.float32)
    return xy, d, d.copy(), np.ones(n, bool)


def test_signed_distance_on_a_straight_road():
    edges = _road()
    q = jnp.array([[10.0, 0.0], [10.0, 4.0], [10.0, 6.0], [10.0, -7.5]])
    sd = np.asarray(drivable.signed_distance(q, *edges))
    np.testing.assert_allclose(sd, [-5.0, -1.0, 1.0, 2.5], atol=0.05)


def test_drivable_cost_zero_inside_grows_outside_gradient_inward():
    edges = _road()

    def traj(y):
        t = np.zeros((5, 6), np.float32)
        t[:, 0] = np.arange(5) * 2.0 + 10
        t[:, 1] = y
        t[:, 2] = 1.0  # heading +x
        return jnp.asarray(t)

    valid = jnp.ones(5, bool)
    cost = lambda y: float(drivable.drivable_cost(traj(y), valid, *edges)[0].sum())
    assert cost(0.0) == 0.0 and cost(3.0) == 0.0  # 1.236 m circles fit
    assert 0 < cost(4.5) < cost(6.0) < cost(8.0)
    g = jax.grad(lambda t: drivable.drivable_cost(t, valid, *edges)[0].sum())(traj(6.0))
    g_below = jax.grad(lambda t: drivable.drivable_cost(t, valid, *edges)[0].sum())(
        traj(-6.0)
    )
    assert np.all(np.asarray(g[:, 1]) > 0.5)  # d cost / dy > 0 above: descend = inward
    assert np.all(np.asarray(g_below[:, 1]) < -0.5)  # below: inward is +y


def test_drivable_loss_in_compute_loss_uses_the_target_mode(tiny):
    cfg = config.override(tiny, ["loss.w_drivable=1.0"])
    sample = _straight_sample(tiny)
    xy, d, dp, ok = _road(tiny.features.num_edge_points)
    xy = xy - np.array([0.0, 4.5], np.float32)  # edges at y = 0.5 and -9.5
    sample = sample.replace(
        targets=sample.targets.replace(
            edge_xy=xy, edge_dir=d, edge_dir_prev=dp, edge_valid=ok
        )
    )
    batch = jax.tree.map(lambda x: jnp.asarray(np.stack([x, x])), sample)
    params = policy.init_train(jax.random.key(0), cfg)

    # One jitted program (the model and loss op by op take minutes on CPU):
    # the loss's drivable term and the same term recomputed on the target mode.
    @jax.jit
    def both(p, b):
        _, m = losses.compute_loss(p, b, jax.random.key(1), cfg, deterministic=True)
        out, ex = policy.apply_net(p["policy"], b.features, cfg)
        r, k, has = losses.target_mode(b.targets, b.features, cfg)
        pred = ex.traj_raw[jnp.arange(2), r, k]
        edges = (b.targets.edge_xy, b.targets.edge_dir, b.targets.edge_dir_prev)
        return m, drivable.drivable_loss(
            pred, b.targets.av_future_valid, *edges, b.targets.edge_valid
        )

    m, want = both(params, batch)
    np.testing.assert_allclose(float(m["drivable"]), float(want), rtol=1e-5)
    assert float(m["drivable"]) > 0  # the AV's circles cross the edge at y = 0.5


# --------------------------------------------------------------------------
# Route conditioning.


def test_model_reads_the_on_route_flags(tiny):
    sample = _straight_sample(tiny)
    f = jax.tree.map(jnp.asarray, sample.features)
    params = policy.init(jax.random.key(0), tiny)
    # One program per config (op by op the model takes most of a minute on CPU).
    plan = jax.jit(policy.plan, static_argnums=2)
    base = plan(params, f, tiny)
    flipped = plan(params, f.replace(ref_on_route=~f.ref_on_route), tiny)
    assert not np.allclose(np.asarray(base.logits), np.asarray(flipped.logits))
    # map tokens: a valid lane piece marked on-route changes the plan
    m = f.map_valid.at[0, :].set(True)
    f2 = f.replace(map_valid=m, map_type=f.map_type.at[0].set(types.MAP_LANE))
    a = plan(params, f2, tiny)
    b = plan(params, f2.replace(map_on_route=f2.map_on_route.at[0].set(True)), tiny)
    assert not np.allclose(np.asarray(a.trajectories), np.asarray(b.trajectories))
    # without the embedding (old checkpoints) the flags are ignored
    old = dataclasses.replace(
        tiny, model=dataclasses.replace(tiny.model, route_embedding=False)
    )
    p_old = policy.init(jax.random.key(0), old)
    x = plan(p_old, f, old)
    y = plan(p_old, f.replace(ref_on_route=~f.ref_on_route), old)
    np.testing.assert_array_equal(np.asarray(x.logits), np.asarray(y.logits))


def test_pieces_on_route_marks_the_route_lane_not_the_opposite_one():
    q0 = 100
    line = np.stack([np.arange(q0) - 10.0, np.zeros(q0)], -1).astype(np.float32)
    paths = datatypes.Paths(
        x=np.stack([line[:, 0]]),
        y=np.stack([line[:, 1]]),
        z=np.zeros((1, q0), np.float32),
        ids=np.zeros((1, q0), np.int32),
        valid=np.ones((1, q0), bool),
        arc_length=np.arange(q0, dtype=np.float32)[None],
        on_route=np.ones((1, 1), bool),
    )
    center = jnp.array(
        [[10.0, 0.3, 0.0], [10.0, 0.0, np.pi], [10.0, 3.5, 0.0], [40.0, -0.5, 0.1]]
    )
    is_lane = jnp.array([True, True, True, False])
    got = feature_build._pieces_on_route(
        center, is_lane, paths, jnp.asarray(line)[None]
    )
    np.testing.assert_array_equal(np.asarray(got), [True, False, False, False])
    off = paths.replace(on_route=np.zeros((1, 1), bool))
    got = feature_build._pieces_on_route(center, is_lane, off, jnp.asarray(line)[None])
    assert not np.asarray(got).any()


def test_crop_does_not_jump_to_a_later_lap_of_a_looping_route():
    # A route that starts 10 m behind the AV, drives a 20 m-radius loop and
    # passes again 0.5 m from the AV (a later lap) 150 m further on.
    back = np.stack([np.linspace(-10, 0, 11), np.full(11, -0.8)], -1)[:-1]
    ang = np.linspace(-np.pi / 2, 1.5 * np.pi, 126)
    loop = np.stack([20 * np.cos(ang), 20 + 20 * np.sin(ang) - 0.8], -1)
    loop[:, 1] += np.linspace(0.0, 0.3, ang.size)  # the later lap passes closer
    ahead = np.stack([np.linspace(0, 60, 61), np.full(61, -0.5)], -1)[1:]
    xy = np.concatenate([back, loop, ahead]).astype(np.float32)
    valid = np.ones(len(xy), bool)
    pts, _, ok, offset = feature_build._resample_line(
        jnp.asarray(xy), jnp.asarray(valid), 10, 1.0
    )
    pts = np.asarray(pts)
    assert abs(float(offset) - 0.8) < 0.05  # projected on the first lap
    assert np.all(np.diff(pts[:, 0]) > 0.5)  # heading +x, continuous from the AV
    # it follows the loop the AV is entering (curving left), not the straight
    # exit lane of the later lap at y = -0.5
    np.testing.assert_allclose(pts[0], [0.0, -0.8], atol=0.05)
    assert pts[-1, 1] > 0.8


# --------------------------------------------------------------------------
# Router health.


def test_router_z_loss_value():
    logits = jnp.array([[0.0, 0.0], [np.log(3.0), 0.0], [5.0, 5.0]])
    valid = jnp.array([True, True, False])
    want = (np.log(2.0) ** 2 + np.log(4.0) ** 2) / 2
    np.testing.assert_allclose(float(moe.router_z_loss(logits, valid)), want, rtol=1e-6)
    assert float(moe.router_z_loss(logits, jnp.zeros(3, bool))) == 0.0


def test_router_norm_bounds_the_gate_logits():
    layer = moe.MoEFFN(4, 4, 2, 1, 3, router_norm=True, return_logits=True)
    h = jnp.ones((3, 4))
    u = jnp.array([[1.0, -2.0, 3.0, 0.5]]) * jnp.array([[1.0], [100.0], [1e4]])
    params = layer.init(jax.random.key(0), h, u)
    *_, logits = layer.apply(params, h, u)
    # a LayerNorm makes the gate input scale-free: 100x features, same logits
    np.testing.assert_allclose(np.asarray(logits[0]), np.asarray(logits[2]), atol=1e-3)
    plain = moe.MoEFFN(4, 4, 2, 1, 3, router_norm=False, return_logits=True)
    p2 = plain.init(jax.random.key(0), h, u)
    *_, l2 = plain.apply(p2, h, u)
    assert float(jnp.abs(l2[2]).max()) > 100 * float(jnp.abs(l2[0]).max())


def test_routing_stats_on_collapsed_and_uniform_routing(tiny):
    e = 4
    shape = (1, 1, 2, 3, e)
    uniform = jnp.full(shape, 1.0 / e)
    collapsed = jnp.zeros(shape).at[..., 0].set(1.0)
    mk = lambda p: types.PlannerOutput(
        trajectories=None,
        logits=None,
        mode_valid=jnp.ones((1, 2, 3), bool),
        ref_free=None,
        has_reference=None,
        router_probs=p,
        router_selected=None,
    )
    s_u = losses.routing_stats(mk(uniform), 2)
    s_c = losses.routing_stats(mk(collapsed), 2)
    np.testing.assert_allclose(float(s_u["router_entropy"]), np.log(e), rtol=1e-5)
    np.testing.assert_allclose(float(s_u["topk_second_weight"]), 0.5, rtol=1e-5)
    assert float(s_c["router_entropy"]) < 1e-6
    assert float(s_c["topk_second_weight"]) < 1e-6


def test_compute_loss_adds_z_and_drivable_terms(tiny):
    sample = _straight_sample(tiny)
    batch = jax.tree.map(lambda x: jnp.asarray(np.stack([x, x])), sample)
    params = policy.init_train(jax.random.key(0), tiny)
    lc = tiny.loss
    # Jitted: the model and loss op by op take a minute on CPU.
    total, m = jax.jit(
        lambda p, b: losses.compute_loss(
            p, b, jax.random.key(1), tiny, deterministic=True
        )
    )(params, batch)
    want = (
        lc.w_reg * m["reg"]
        + lc.w_cls * m["cls"]
        + lc.w_ref_free * m["ref_free"]
        + lc.w_disp * m["disp"]
        + m["bal"]
        + m["z"]
        + lc.w_pred * m["pred"]
        + lc.w_drivable * m["drivable"]
    )
    np.testing.assert_allclose(float(total), float(want), rtol=1e-5)
    assert float(m["z"]) > 0 and tiny.model.use_aux_prediction


# --------------------------------------------------------------------------
# Smooth trajectory head.


def test_smoothing_matrix_rows_and_linear_signals():
    from carplan_jax.model import decoder

    s = decoder.smoothing_matrix(80, 2.0)
    np.testing.assert_allclose(s.sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(decoder.smoothing_matrix(5, 0.0), np.eye(5))
    lin = np.arange(80, dtype=np.float32) * 0.7 + 3.0
    np.testing.assert_allclose((s @ lin)[10:70], lin[10:70], atol=1e-3)
    noise = np.random.default_rng(0).normal(size=80).astype(np.float32)
    assert np.std(np.diff(s @ noise, 3)) < 0.05 * np.std(np.diff(noise, 3))


def test_smoothed_head_has_lower_jerk_with_the_same_weights():
    from carplan_jax.model import decoder

    q = jax.random.normal(jax.random.key(0), (3, 16))
    raw = decoder.TrajectoryHead(16, 80, 0.0)
    smooth = decoder.TrajectoryHead(16, 80, 2.0)
    params = raw.init(jax.random.key(1), q)
    t_raw, l_raw = raw.apply(params, q)
    t_smooth, l_smooth = smooth.apply(params, q)
    np.testing.assert_array_equal(np.asarray(l_raw), np.asarray(l_smooth))
    jerk = lambda t: float(jnp.std(jnp.diff(t[..., :2], 3, axis=-2)))
    assert jerk(t_smooth) < 0.1 * jerk(t_raw)
