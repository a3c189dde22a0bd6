"""Metrics: hand-built cases with known answers, jit/vmap parity, the real scene."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import datatypes, metrics

T = 91


class _Jitted:
    """`metrics` functions, jitted once (eager JAX compiles every op separately)."""

    def __init__(self):
        self._cache = {}

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._cache:
            static = ("k",) if name == "prefilter_road_edges" else ()
            static += ("max_accel",) if name == "kinematic_infeasibility" else ()
            self._cache[name] = jax.jit(getattr(metrics, name), static_argnames=static)
        return self._cache[name]


J = _Jitted()


def make_traj(xy, yaw=None, length=4.0, width=2.0, valid=None, z=0.0, vel=None):
    """Trajectory from `xy (A, T, 2)`; scalars broadcast."""
    xy = np.asarray(xy, np.float32)
    a, t = xy.shape[:2]
    shape = (a, t)
    if yaw is None:
        yaw = np.zeros(shape)
    if valid is None:
        valid = np.ones(shape, bool)
    if vel is None:
        vel = np.zeros(shape + (2,))
    bc = lambda v: jnp.asarray(np.broadcast_to(np.asarray(v, np.float32), shape))
    return datatypes.Trajectory(
        x=bc(xy[..., 0]),
        y=bc(xy[..., 1]),
        z=bc(z),
        vel_x=bc(np.asarray(vel)[..., 0]),
        vel_y=bc(np.asarray(vel)[..., 1]),
        yaw=bc(yaw),
        valid=jnp.asarray(np.broadcast_to(valid, shape)),
        timestamp_micros=jnp.zeros(shape, jnp.int32),
        length=bc(
            np.asarray(length, np.float32)[..., None] if np.ndim(length) else length
        ),
        width=bc(np.asarray(width, np.float32)[..., None] if np.ndim(width) else width),
        height=bc(1.5),
    )


def make_roadgraph(xyz, dirs, types, ids, valid=None):
    xyz = np.asarray(xyz, np.float32)
    dirs = np.asarray(dirs, np.float32)
    r = xyz.shape[0]
    if valid is None:
        valid = np.ones(r, bool)
    return datatypes.RoadgraphPoints(
        x=jnp.asarray(xyz[:, 0]),
        y=jnp.asarray(xyz[:, 1]),
        z=jnp.asarray(xyz[:, 2]),
        dir_x=jnp.asarray(dirs[:, 0]),
        dir_y=jnp.asarray(dirs[:, 1]),
        dir_z=jnp.asarray(dirs[:, 2]),
        types=jnp.asarray(np.broadcast_to(types, (r,)), jnp.int32),
        ids=jnp.asarray(np.broadcast_to(ids, (r,)), jnp.int32),
        valid=jnp.asarray(valid),
    )


def straight_edge(y=0.0, x0=-50, x1=50, z=0.0, ident=1, direction=1.0, etype=15):
    """A road edge polyline along y = const, 1 m samples, last dir = 0."""
    xs = np.arange(x0, x1 + 1, dtype=np.float32)
    if direction < 0:
        xs = xs[::-1]
    n = len(xs)
    xyz = np.stack([xs, np.full(n, y), np.full(n, z)], -1)
    dirs = np.zeros((n, 3), np.float32)
    dirs[:-1, 0] = direction
    return xyz, dirs, np.full(n, etype), np.full(n, ident)


def concat_rg(*parts):
    xyz, dirs, types, ids = (np.concatenate(p) for p in zip(*parts, strict=True))
    return make_roadgraph(xyz, dirs, types, ids)


def make_state(traj, roadgraph=None, sdc=0, timestep=10, paths=None, log=None):
    a = traj.num_objects
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(a, dtype=jnp.int32),
        object_types=jnp.ones(a, jnp.int32),
        is_sdc=jnp.arange(a) == sdc,
        is_modeled=jnp.zeros(a, bool),
        is_valid=jnp.ones(a, bool),
        objects_of_interest=jnp.zeros(a, bool),
        is_controlled=jnp.arange(a) == sdc,
    )
    if roadgraph is None:
        roadgraph = concat_rg(straight_edge())
    state = datatypes.make_simulator_state(
        log if log is not None else traj,
        meta,
        roadgraph,
        datatypes.TrafficLights.empty(2, traj.num_timesteps),
        sdc_paths=paths,
        timestep=timestep,
    )
    # The sim equals `traj` everywhere (tests set the sim directly).
    return state.replace(sim_trajectory=traj)


def static_xy(points):
    """`(A, 2)` positions held for all T steps -> `(A, T, 2)`."""
    p = np.asarray(points, np.float32)
    return np.broadcast_to(p[:, None, :], (p.shape[0], T, 2))


# ------------------------------------------------------------------ MetricResult


def test_masked_value():
    r = metrics.MetricResult(jnp.array([1.0, 2.0]), jnp.array([True, False]))
    np.testing.assert_array_equal(r.masked_value(), [1.0, 0.0])


# ------------------------------------------------------------------ overlap


def test_overlap_touching_overlapping_invalid():
    # 0 and 1 touch (centres 4 m apart, length 4): no overlap. 2 overlaps 3.
    # 4 sits on 0 but is invalid: ignored, and its own result is invalid.
    xy = static_xy([[0, 0], [4, 0], [20, 0], [21, 0], [0.5, 0]])
    valid = np.ones((5, T), bool)
    valid[4] = False
    st = make_state(make_traj(xy, valid=valid))
    r = J.overlap(st)
    np.testing.assert_array_equal(r.value, [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(r.valid, [1, 1, 1, 1, 0])
    sdc = J.sdc_overlap(st)
    assert float(sdc.value) == 0.0 and bool(sdc.valid)
    st2 = make_state(make_traj(xy, valid=valid), sdc=2)
    assert float(J.sdc_overlap(st2).value) == 1.0


def test_sdc_overlap_equals_full_row():
    rng = np.random.default_rng(0)
    a = 24
    pos = rng.uniform(-8, 8, (a, 2))
    yaw = rng.uniform(-np.pi, np.pi, (a, 1))
    valid = rng.uniform(size=(a, 1)) > 0.2
    traj = make_traj(
        static_xy(pos),
        yaw=np.broadcast_to(yaw, (a, T)),
        valid=np.broadcast_to(valid, (a, T)),
    )
    full = J.overlap(make_state(traj))
    for sdc in range(a):
        r = J.sdc_overlap(make_state(traj, sdc=sdc))
        assert float(r.value) == float(full.value[sdc]), sdc
        assert bool(r.valid) == bool(full.valid[sdc])
    assert 0 < float(full.masked_value().sum()) < a  # both outcomes occur


# ------------------------------------------------------------------ offroad


@pytest.mark.parametrize(
    "y, expected", [(2.0, 0.0), (-2.0, 1.0), (0.5, 1.0), (1.01, 0.0)]
)
def test_offroad_side_of_edge(y, expected):
    # Edge along y=0 heading +x: the drivable side is the left (y > 0). Box
    # 4 x 2, so at y=0.5 its right corners (y=-0.5) are across the edge.
    st = make_state(make_traj(static_xy([[0, y]])))
    r = J.offroad(st)
    assert float(r.value[0]) == expected
    assert bool(r.valid[0])
    assert float(J.sdc_offroad(st, st.roadgraph_points).value) == expected


def test_offroad_reversed_edge_flips_side():
    rg = concat_rg(straight_edge(direction=-1.0))
    st = make_state(make_traj(static_xy([[0, 2.0], [0, -2.0]])), roadgraph=rg)
    np.testing.assert_array_equal(J.offroad(st).value, [1, 0])


def test_offroad_z_stretch_separates_overpass():
    # On-road at y=+2 w.r.t. the ground edge (z=0). An overpass edge 5 m up runs
    # right above the box in the opposite direction (it would say offroad):
    # xy distance 0.5..1.5 vs 2, but the stretched dz (10 m) makes it far.
    ground = straight_edge(y=0.0, z=0.0, ident=1)
    overpass = straight_edge(y=2.5, z=5.0, ident=2, direction=-1.0)
    st = make_state(
        make_traj(static_xy([[0, 2.0]]), z=0.0), roadgraph=concat_rg(ground, overpass)
    )
    assert float(J.offroad(st).value[0]) == 0.0
    # At the overpass height, the overpass edge is nearest and the box is offroad.
    st_up = make_state(
        make_traj(static_xy([[0, 2.0]]), z=5.0), roadgraph=concat_rg(ground, overpass)
    )
    assert float(J.offroad(st_up).value[0]) == 1.0


def test_offroad_z_stretch_factor_is_two():
    # Query at (0, 2, z=0). Ground edge y=0, z=0: on-road, d^2 = 4. A raised
    # edge at y=2.5 (the query is on its right: offroad), xy d^2 = 0.25, height
    # dz. Nearest is the raised edge iff 0.25 + (s dz)^2 < 4: with s = 2 for
    # dz < 0.968, with s = 1 for dz < 1.936. dz = 1.5 separates the two.
    q = jnp.array([[0.0, 2.0]])
    for dz, expected_offroad in ((0.5, True), (1.5, False), (2.5, False)):
        rg = concat_rg(
            straight_edge(y=0.0, z=0.0, ident=1),
            straight_edge(y=2.5, z=dz, ident=2),
        )
        d, _ = J.signed_distance_to_road_edge(q, jnp.zeros(1), rg)
        assert (float(d[0]) > 0) is expected_offroad, dz
        # The prefilter uses the same stretched distance.
        st = make_state(make_traj(static_xy([[0, 2.0]]), length=0.2, width=0.2), rg)
        rs = J.sdc_offroad(st, J.prefilter_road_edges(st, k=8))
        assert (float(rs.value) == 1.0) is expected_offroad, dz


def test_offroad_polyline_end_sign_zero():
    # A single road-edge sample with dir = 0 (polyline end) is nearest to every
    # corner: sign 0 -> distance 0 -> not offroad, wherever the box is.
    rg = make_roadgraph([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [15], [7])
    for pos in ([5.0, 0.0], [0.0, -5.0], [-3.0, 3.0]):
        st = make_state(make_traj(static_xy([pos])), roadgraph=rg)
        assert float(J.offroad(st).value[0]) == 0.0


def _corner_edge():
    """Edge id 3: +x along y=0 to the corner (0, 0), then +y along x=0."""
    xs = np.arange(-10, 1, dtype=np.float32)
    ys = np.arange(1, 11, dtype=np.float32)
    xyz = np.concatenate(
        [np.stack([xs, 0 * xs, 0 * xs], -1), np.stack([0 * ys, ys, 0 * ys], -1)]
    )
    dirs = np.zeros_like(xyz)
    dirs[: len(xs) - 1, 0] = 1.0
    dirs[len(xs) - 1 :, 1] = 1.0
    dirs[-1] = 0.0
    return make_roadgraph(xyz, dirs, 15, 3), len(xs) - 1


def test_offroad_prior_index_rule():
    # One edge polyline (id 3): +x along y=0 up to the corner (0, 0), then +y along
    # x=0. The corner sample's own dir is +y, its prior sample's dir is +x. The
    # rule uses c_prior when it is smaller, i.e. a point counts as offroad only if
    # it is right of BOTH segments (Waymax's rule, reproduced as is).
    rg, corner = _corner_edge()
    # Nearest sample of all three queries is the corner (0, 0):
    # (-0.3, 0.2): c = -0.3, c_prior = -0.2 -> on-road.
    # (0.2, -0.3): c = 0.2, c_prior = 0.3 (not smaller) -> offroad.
    # (0.3, 0.2): c = 0.3 but c_prior = -0.2 < c -> on-road by the prior rule.
    q = jnp.array([[-0.3, 0.2], [0.2, -0.3], [0.3, 0.2]])
    d, has = J.signed_distance_to_road_edge(q, jnp.zeros(3), rg)
    assert bool(has)
    assert float(d[0]) < 0 and float(d[1]) > 0 and float(d[2]) < 0
    # A different id on the prior sample disables the rule: (0.3, 0.2) offroad.
    rg2 = rg.replace(ids=rg.ids.at[corner:].set(4))
    d2, _ = J.signed_distance_to_road_edge(q, jnp.zeros(3), rg2)
    assert float(d2[2]) > 0


def test_offroad_no_road_edges():
    # Only a lane (type 2) and an invalid edge: no candidates -> not offroad.
    xyz, dirs, _, ids = straight_edge()
    types = np.full(len(ids), 2)
    types[0] = 15
    valid = np.ones(len(ids), bool)
    valid[0] = False
    rg = make_roadgraph(xyz, dirs, types, ids, valid)
    st = make_state(make_traj(static_xy([[0, -2.0], [0, 2.0]])), roadgraph=rg)
    r = J.offroad(st)
    np.testing.assert_array_equal(r.value, [0, 0])
    np.testing.assert_array_equal(r.valid, [False, False])
    rs = J.sdc_offroad(st, J.prefilter_road_edges(st, k=8))
    assert float(rs.value) == 0.0 and not bool(rs.valid)
    # Type 14 (ROAD_EDGE_UNKNOWN) is not a road edge either.
    st14 = make_state(
        make_traj(static_xy([[0, -2.0]])), roadgraph=concat_rg(straight_edge(etype=14))
    )
    assert float(J.offroad(st14).value[0]) == 0.0


# ------------------------------------------------------------------ prefilter


def _wiggly_scene(seed):
    """SDC driving a sine along +x between two edges, plus distant edge clutter."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    sdc = np.stack([t * 0.8 - 30, 1.5 * np.sin(t / 9.0)], -1)
    other = np.stack([t * 0.0 + 5, t * 0.0 + 30], -1)
    xy = np.stack([other, sdc])  # SDC in slot 1
    yaw = np.stack([np.zeros(T), np.arctan2(np.gradient(sdc[:, 1]), 0.8)])
    parts = [
        straight_edge(y=-4.0, x0=-60, x1=60, ident=1),
        straight_edge(y=4.0, x0=-60, x1=60, ident=2, direction=-1.0),
    ]
    for i in range(8):  # far-away clutter with random directions
        y0 = rng.uniform(20, 80) * rng.choice([-1, 1])
        parts.append(straight_edge(y=y0, x0=-40, x1=40, ident=10 + i, etype=16))
    rg = concat_rg(*parts)
    perm = rng.permutation(rg.num_points)  # shuffled order breaks index adjacency
    return xy, yaw, rg, perm


@pytest.mark.parametrize("offset", [0.0, 2.2, -3.0, 5.0])
def test_prefiltered_offroad_equals_full(offset):
    xy, yaw, rg, _ = _wiggly_scene(0)
    log = make_traj(xy, yaw=yaw)
    sim_xy = xy.copy()
    sim_xy[1, :, 1] += offset  # the SDC deviates laterally from its log
    sim = make_traj(sim_xy, yaw=yaw)
    st0 = make_state(sim, roadgraph=rg, sdc=1, log=log)
    # 200 of the 482 edge samples: enough for the SDC's deviation (see docstring).
    filt = J.prefilter_road_edges(st0, k=200)
    assert filt.num_points == 400

    def both(t):
        st = st0.replace(timestep=t)
        return J.sdc_offroad(st, filt).value, J.offroad(st).value[1]

    got, want = jax.jit(jax.vmap(both))(jnp.arange(10, T))
    np.testing.assert_array_equal(got, want)
    seen = set(np.asarray(got).tolist())
    if abs(offset) > 3.5:
        assert seen == {1.0}
    if offset == 0.0:
        assert seen == {0.0}


def test_prefilter_keeps_prior_sample():
    xy, yaw, rg, _ = _wiggly_scene(1)
    st = make_state(make_traj(xy, yaw=yaw), roadgraph=rg, sdc=1)
    filt = J.prefilter_road_edges(st, k=40)
    # Odd slots are the kept samples; each even slot is the preceding roadgraph
    # sample (same id inside a polyline), never a candidate itself.
    assert not bool(jnp.any(filt.valid[0::2]))
    assert bool(jnp.all(filt.valid[1::2]))
    np.testing.assert_allclose(
        filt.x[0::2][filt.ids[0::2] == filt.ids[1::2]]
        + filt.dir_x[0::2][filt.ids[0::2] == filt.ids[1::2]],
        filt.x[1::2][filt.ids[0::2] == filt.ids[1::2]],
        atol=1e-6,
    )
    # k larger than the roadgraph is clipped; fewer edges than k -> invalid slots.
    big = J.prefilter_road_edges(st, k=10**6)
    assert big.num_points == 2 * rg.num_points
    assert int(big.valid.sum()) == rg.num_points


def test_prefilter_carries_prior_sample_for_the_rule():
    # k = 1 keeps only the corner sample; the prior-index rule still needs the
    # dropped sample before it, which the layout carries in the even slot.
    rg, _ = _corner_edge()
    xy = static_xy([[0.3, 0.2]])
    st = make_state(make_traj(xy, length=0.1, width=0.1), roadgraph=rg)
    filt = J.prefilter_road_edges(st, k=1)
    assert filt.num_points == 2 and float(filt.x[1]) == 0.0 and float(filt.y[1]) == 0
    q = jnp.array([[0.3, 0.2], [0.2, -0.3], [-0.3, 0.2]])
    d_full, _ = J.signed_distance_to_road_edge(q, jnp.zeros(3), rg)
    d_filt, _ = J.signed_distance_to_road_edge(q, jnp.zeros(3), filt)
    np.testing.assert_array_equal(d_filt, d_full)
    assert float(d_filt[0]) < 0  # on-road only thanks to the prior sample
    assert float(J.sdc_offroad(st, filt).value) == float(J.offroad(st).value[0])


def test_prefilter_fewer_edges_than_k():
    xyz, dirs, types, ids = straight_edge(x0=-3, x1=3)
    lanes = straight_edge(y=10.0, etype=2, ident=9)
    rg = concat_rg((xyz, dirs, types, ids), lanes)
    st = make_state(make_traj(static_xy([[0, 2.0]])), roadgraph=rg)
    filt = J.prefilter_road_edges(st, k=20)
    assert int(filt.valid.sum()) == 7
    assert float(J.sdc_offroad(st, filt).value) == float(J.offroad(st).value[0])


# ------------------------------------------------------------------ log divergence


def test_log_divergence_known_value():
    log_xy = static_xy([[0, 0], [10, 10]])
    sim_xy = log_xy.copy()
    sim_xy[0, :, :] += [3.0, 4.0]
    valid = np.ones((2, T), bool)
    valid[1, 10] = False
    st = make_state(make_traj(sim_xy, valid=valid), log=make_traj(log_xy))
    r = J.log_divergence(st)
    np.testing.assert_allclose(r.value[0], 5.0, rtol=1e-6)
    np.testing.assert_array_equal(r.valid, [True, False])


# ------------------------------------------------------------------ kinematics


def _moving(a_per_step, kappa_jump=False):
    """One object at 10 m/s; optionally jumps speed / heading at t=10."""
    vel = np.zeros((1, T, 2))
    vel[..., 0] = 10.0
    yaw = np.zeros((1, T))
    if a_per_step:
        vel[0, 10:, 0] += a_per_step
    if kappa_jump:
        yaw[0, 10:] = 0.5
        vel[0, 10:] = 10.0 * np.stack([np.cos(0.5), np.sin(0.5)])
    xy = np.cumsum(vel * 0.1, axis=1)
    return make_traj(xy, yaw=yaw, vel=vel)


@pytest.mark.parametrize(
    "dv, kappa_jump, expected, upstream",
    [
        (0.0, False, 0.0, 0.0),  # constant speed
        (0.5, False, 0.0, 0.0),  # 5 m/s^2
        (0.8, False, 1.0, 0.0),  # 8 m/s^2: LD-infeasible, fine for upstream 10.4
        (2.0, False, 1.0, 1.0),  # 20 m/s^2
        (0.0, True, 1.0, 1.0),  # 0.5 rad in 1 m: kappa 0.5
    ],
)
def test_kinematic_infeasibility(dv, kappa_jump, expected, upstream):
    st = make_state(_moving(dv, kappa_jump))
    r = J.kinematic_infeasibility(st)
    assert float(r.value[0]) == expected and bool(r.valid[0])
    r_up = J.kinematic_infeasibility(st, max_accel=metrics.UPSTREAM_MAX_ACCEL)
    assert float(r_up.value[0]) == upstream
    # t = 0 has no previous step.
    assert not bool(
        J.kinematic_infeasibility(st.replace(timestep=jnp.int32(0))).valid[0]
    )


# ------------------------------------------------------------------ LD progression


def _line_log(speed=1.0, stop_at=None):
    x = np.arange(T, dtype=np.float32) * speed * 0.1 * 10  # speed m per step
    if stop_at is not None:
        x = np.minimum(x, stop_at)
    return np.stack([x, np.zeros(T)], -1)[None]  # (1, T, 2)


def test_ld_progression_stationary_sdc():
    log_xy = _line_log(speed=1.0)  # 1 m per step -> D = 90 m
    sim_xy = log_xy.copy()
    sim_xy[0, 10:] = log_xy[0, 10]  # the SDC stops at its t=10 position
    st = make_state(make_traj(sim_xy), log=make_traj(log_xy), timestep=60)
    r = J.ld_progression(st)
    np.testing.assert_allclose(float(r.value), 10.0 / 90.0, rtol=1e-5)
    assert bool(r.valid)


def test_ld_progression_log_following_reaches_one():
    log_xy = _line_log(speed=1.0)
    st = make_state(make_traj(log_xy))
    vals = [
        float(J.ld_progression(st.replace(timestep=jnp.int32(t))).value)
        for t in range(10, T)
    ]
    np.testing.assert_allclose(vals[0], 10.0 / 90.0, rtol=1e-5)
    assert all(b >= a for a, b in zip(vals, vals[1:], strict=False))
    assert vals[-1] == 1.0
    # remain <= 3 m from t = 87 on (90 - 87 = 3 m): exactly 1.
    assert vals[87 - 10] == 1.0 and vals[86 - 10] < 1.0


def test_ld_progression_short_log_is_one():
    log_xy = _line_log(speed=1.0, stop_at=2.5)  # D = 2.5 m <= 3 m
    sim_xy = np.full_like(log_xy, -20.0)
    st = make_state(make_traj(sim_xy), log=make_traj(log_xy))
    assert float(J.ld_progression(st).value) == 1.0


def test_ld_progression_invalid_sdc():
    log_xy = _line_log()
    valid = np.ones((1, T), bool)
    valid[0, 10] = False
    st = make_state(make_traj(log_xy, valid=valid), log=make_traj(log_xy))
    assert not bool(J.ld_progression(st).valid)


# ------------------------------------------------------------------ route progression


def _paths(on_route=(True, False)):
    q = 200
    s = np.arange(q, dtype=np.float32)
    xs = np.stack([s - 50.0, s - 50.0])  # path 0 along y=0, path 1 along y=30
    ys = np.stack([np.zeros(q), np.full(q, 30.0)]).astype(np.float32)
    return datatypes.Paths(
        x=jnp.asarray(xs),
        y=jnp.asarray(ys),
        z=jnp.zeros((2, q)),
        ids=jnp.zeros((2, q), jnp.int32),
        valid=jnp.ones((2, q), bool),
        arc_length=jnp.asarray(np.stack([s, s])),
        on_route=jnp.asarray(np.array(on_route)[:, None]),
    )


def test_route_progression_straight_path():
    log_xy = _line_log(speed=1.0)  # x from 0 to 90 on y = 0
    st = make_state(make_traj(log_xy), paths=_paths(), timestep=45)
    r = J.route_progression(st)
    np.testing.assert_allclose(float(r.value), 45.0 / 90.0, rtol=1e-5)
    assert bool(r.valid)
    # Uncapped: beyond the log end.
    sim_xy = log_xy.copy()
    sim_xy[0, 45] = [120.0, 0.0]
    st2 = make_state(
        make_traj(sim_xy), log=make_traj(log_xy), paths=_paths(), timestep=45
    )
    np.testing.assert_allclose(
        float(J.route_progression(st2).value), 120 / 90, rtol=1e-5
    )


def test_route_progression_no_on_route_path():
    st = make_state(make_traj(_line_log()), paths=_paths((False, False)))
    r = J.route_progression(st)
    assert float(r.value) == 0.0 and not bool(r.valid)
    st_none = make_state(make_traj(_line_log()))  # no sdc_paths at all
    assert float(J.route_progression(st_none).value) == 0.0


# ------------------------------------------------------------------ bundles, jit, vmap


def _batch_states():
    xy, yaw, rg, _ = _wiggly_scene(2)
    states = []
    for i, off in enumerate([0.0, 4.5, -1.0]):
        sim_xy = xy.copy()
        sim_xy[1, :, 1] += off
        sim_xy[0, :, :] = sim_xy[1] + [(1.0, 2.5, 6.0)[i], 0.0]  # the other car
        traj = make_traj(sim_xy, yaw=yaw)
        states.append(
            make_state(
                traj,
                roadgraph=rg,
                sdc=1,
                log=make_traj(xy, yaw=yaw),
                paths=_paths(),
                timestep=10 + 20 * i,
            )
        )
    return states


def _tree_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(
            np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-6, atol=1e-6
        )


def test_jit_vmap_match_eager_loop():
    """jit(vmap(f)) over a batch == the un-jitted per-scenario loop."""
    states = _batch_states()
    batch = datatypes.stack_states(states)
    # Eager loop for the SDC kernels (no jit anywhere).
    filts = [metrics.prefilter_road_edges(s, k=32) for s in states]
    sdc_loop = [metrics.sdc_metrics(s, f) for s, f in zip(states, filts, strict=True)]
    # (The full metrics reuse the same primitives; jit them to keep the test fast.)
    full_loop = [J.run_metrics(s) for s in states]

    @jax.jit
    @jax.vmap
    def batched(s):
        f = metrics.prefilter_road_edges(s, k=32)
        return f, metrics.sdc_metrics(s, f), metrics.run_metrics(s)

    bfilt, sdc_out, full_out = batched(batch)
    _tree_equal(bfilt, jax.tree.map(lambda *x: jnp.stack(x), *filts))
    for i in range(len(states)):
        _tree_equal(jax.tree.map(lambda x, i=i: x[i], sdc_out), sdc_loop[i])
        _tree_equal(jax.tree.map(lambda x, i=i: x[i], full_out), full_loop[i])
    assert sdc_out["overlap"].value.shape == (3,)
    assert full_out["overlap"].value.shape == (3, 2)
    # Sanity on values: the lateral 4.5 m offset drives scenario 1 off the road;
    # the other car sits 1 or 2.5 m ahead (overlap), then 6 m (none).
    assert [float(v) for v in sdc_out["offroad"].value] == [0.0, 1.0, 0.0]
    assert [float(v) for v in sdc_out["overlap"].value] == [1.0, 1.0, 0.0]
    # The SDC kernels agree with the SDC rows of the full metrics.
    np.testing.assert_array_equal(
        sdc_out["overlap"].value, full_out["overlap"].value[:, 1]
    )
    np.testing.assert_array_equal(
        sdc_out["offroad"].value, full_out["offroad"].value[:, 1]
    )
    np.testing.assert_array_equal(
        sdc_out["progression"].value, full_out["ld_progression"].value
    )


def test_run_metrics_unknown_name():
    with pytest.raises(ValueError, match="unknown metrics"):
        metrics.run_metrics(_batch_states()[0], ("nope",))


# ------------------------------------------------------------------ real scene


@pytest.fixture(scope="module")
def womd_state(womd_example_path):
    from waymax_lite import io

    state = next(iter(io.load_womd(womd_example_path)))
    return jax.tree.map(jnp.asarray, state)


@pytest.mark.womd
def test_real_scene_logged_sdc_clean_and_prefilter_exact(womd_state):
    state = womd_state.replace(timestep=jnp.int32(10))
    # Log replay as the simulator does it: the sim is the log with z frozen at t=10.
    log = state.log_trajectory
    z10 = jnp.broadcast_to(log.z[:, 10:11], log.z.shape)
    state = state.replace(sim_trajectory=log.replace(z=z10))
    filt = jax.jit(metrics.prefilter_road_edges)(state)
    sdc = state.object_metadata.sdc_index

    def per_t(t):
        s = state.replace(timestep=t)
        return (
            J.sdc_overlap(s).value,
            J.overlap(s).value[sdc],
            J.sdc_offroad(s, filt).value,
            J.sdc_offroad(s, s.roadgraph_points).value,
            J.ld_progression(s).value,
        )

    ov, ov_full, off_f, off_full, prog = jax.jit(jax.vmap(per_t))(jnp.arange(10, 91))
    assert not np.any(np.asarray(ov)) and not np.any(np.asarray(ov_full))
    assert not np.any(np.asarray(off_f)) and not np.any(np.asarray(off_full))
    np.testing.assert_array_equal(off_f, off_full)
    # The full all-object kernel agrees with the SDC kernel at t = 10.
    full10 = jax.jit(metrics.offroad)(state)
    assert float(full10.value[sdc]) == float(off_full[0])
    assert bool(jnp.all(full10.valid))
    prog = np.asarray(prog)
    assert np.all(np.diff(prog) >= -1e-6) and prog[-1] == 1.0


@pytest.mark.womd
def test_real_scene_prefilter_exact_for_shifted_sdc(womd_state):
    """A laterally shifted SDC (4 m left of its log) leaves the road at some steps;
    the prefiltered offroad still equals the full one at every step."""
    log = womd_state.log_trajectory
    z10 = jnp.broadcast_to(log.z[:, 10:11], log.z.shape)
    sdc = womd_state.object_metadata.sdc_index
    yaw = log.yaw[sdc]
    sim = log.replace(
        x=log.x.at[sdc].add(-4.0 * jnp.sin(yaw)),
        y=log.y.at[sdc].add(4.0 * jnp.cos(yaw)),
        z=z10,
    )
    state = womd_state.replace(sim_trajectory=sim, timestep=jnp.int32(10))
    filt = J.prefilter_road_edges(state, k=256)

    def per_t(t):
        s = state.replace(timestep=t)
        return (
            metrics.sdc_offroad(s, filt).value,
            metrics.sdc_offroad(s, s.roadgraph_points).value,
        )

    got, want = jax.jit(jax.vmap(per_t))(jnp.arange(10, 91))
    np.testing.assert_array_equal(got, want)
    assert 0 < int(np.sum(want)) < 81
