import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import geometry


def test_wrap_angle_range():
    a = jnp.linspace(-10, 10, 101)
    w = geometry.wrap_angle(a)
    assert float(w.min()) >= -np.pi and float(w.max()) < np.pi
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-5)


def _angles_near_the_wrap_points(n_random: int = 200_000) -> np.ndarray:
    """Random float32 angles in (-3 pi, 3 pi) and the 50 floats on either side of
    every point where a wrap or its sign fix changes branch."""
    rng = np.random.default_rng(0)
    out = [rng.uniform(-3 * np.pi, 3 * np.pi, n_random).astype(np.float32)]
    pi, turn = np.float32(np.pi), np.float32(2 * np.pi)
    for c in (
        -3 * pi,
        -turn - pi,
        -turn,
        -pi,
        0,
        pi,
        turn - pi,
        turn,
        turn + pi,
        3 * pi,
    ):
        for direction in (np.inf, -np.inf):
            v = np.float32(c)
            for _ in range(50):
                out.append(np.array([v], np.float32))
                v = np.nextafter(v, np.float32(direction))
    x = np.concatenate(out + [np.array([0.0, -0.0], np.float32)])
    return x[np.abs(x) < 3 * np.pi]


@pytest.mark.parametrize("jit", [False, True])
def test_wrap_angle_bounded_equals_wrap_angle_bit_for_bit(jit):
    x = _angles_near_the_wrap_points()
    plain, bounded = geometry.wrap_angle, geometry.wrap_angle_bounded
    if jit:  # XLA folds constant additions: the selects must keep it from it
        plain, bounded = jax.jit(plain), jax.jit(bounded)
    want = np.asarray(plain(jnp.asarray(x)))
    got = np.asarray(bounded(jnp.asarray(x)))
    np.testing.assert_array_equal(got.view(np.int32), want.view(np.int32))
    # Fused into a comparison, as the features use it.
    near = lambda f: jax.jit(lambda a: jnp.abs(f(a)) <= np.pi / 4)  # noqa: E731
    np.testing.assert_array_equal(
        np.asarray(near(geometry.wrap_angle_bounded)(x)),
        np.asarray(near(geometry.wrap_angle)(x)),
    )


def test_box_corners_order():
    corners = geometry.box_corners(jnp.array([1.0, 2.0, 4.0, 2.0, 0.0]))
    np.testing.assert_allclose(corners, [[3, 1], [3, 3], [-1, 3], [-1, 1]])


@pytest.mark.parametrize(
    "b, expected",
    [
        ([0.0, 0.0, 2.0, 2.0, 0.0], True),  # identical
        ([2.0, 0.0, 2.0, 2.0, 0.0], False),  # touching edges
        ([1.9, 0.0, 2.0, 2.0, 0.0], True),
        ([2.3, 0.0, 2.0, 2.0, np.pi / 4], True),  # rotated corner pokes in
        ([2.5, 0.0, 2.0, 2.0, np.pi / 4], False),
        ([0.0, 5.0, 10.0, 1.0, np.pi / 2], True),  # long box crossing
    ],
)
def test_has_overlap_known_cases(b, expected):
    a = jnp.array([0.0, 0.0, 2.0, 2.0, 0.0])
    assert bool(geometry.has_overlap(a, jnp.array(b))) is expected
    assert bool(geometry.has_overlap(jnp.array(b), a)) is expected


def test_pairwise_overlap_masks_and_diagonal():
    boxes = jnp.array([[0, 0, 2, 2, 0], [1, 0, 2, 2, 0], [1, 0, 2, 2, 0.0]])
    valid = jnp.array([True, True, False])
    m = geometry.pairwise_overlap(boxes, valid)
    np.testing.assert_array_equal(
        m, [[False, True, False], [True, False, False], [False, False, False]]
    )


def test_frames_roundtrip_and_jit():
    pts = jax.random.normal(jax.random.key(0), (5, 2))
    o, yaw = jnp.array([3.0, -1.0]), jnp.array(0.7)
    back = jax.jit(geometry.from_frame)(geometry.to_frame(pts, o, yaw), o, yaw)
    np.testing.assert_allclose(back, pts, atol=1e-5)


def _both_ways(a, b):
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    ab, ba = bool(geometry.has_overlap(a, b)), bool(geometry.has_overlap(b, a))
    assert ab == ba
    return ab


def test_small_box_inside_big_one():
    # No edge of the big box meets the small one; every projection nests.
    big = [0.0, 0.0, 10.0, 6.0, 0.4]
    assert _both_ways(big, [0.5, -0.3, 1.0, 0.5, 1.2])
    assert _both_ways(big, [0.0, 0.0, 10.0, 6.0, 0.4])  # identical
    assert not _both_ways(big, [20.0, 0.0, 1.0, 0.5, 1.2])


@pytest.mark.parametrize("yaw", [0.0, 0.3, np.pi / 4])
def test_plus_sign_cross_without_corners_inside(yaw):
    # A 6 x 1 bar and a 1 x 6 bar crossing at their centres: no corner of
    # either box lies inside the other, yet they overlap.
    a = [0.0, 0.0, 6.0, 1.0, yaw]
    b = [0.0, 0.0, 1.0, 6.0, yaw]
    ca = np.asarray(geometry.box_corners(jnp.asarray(a)))
    local = np.asarray(geometry.to_frame(jnp.asarray(ca), jnp.zeros(2), yaw))
    assert (np.abs(local[:, 0]) > 0.5).all()  # a's corners outside b
    assert _both_ways(a, b)
    # Shifted along the long bar past b's half-width: apart.
    shift = 3.6 * np.array([np.cos(yaw), np.sin(yaw)])
    assert not _both_ways(a, [shift[0], shift[1], 1.0, 6.0, yaw])


def test_rotated_touching_boxes():
    r = np.sqrt(2.0)
    a = [0.0, 0.0, 2.0, 2.0, np.pi / 4]
    # Face to face along a's 45-degree axis: centres 2 m apart touch.
    for d, expected in ((2.0, False), (2.0 - 1e-3, True), (2.0 + 1e-3, False)):
        assert _both_ways(a, [d / r, d / r, 2.0, 2.0, np.pi / 4]) is expected
    # A diamond's corner touching an axis-aligned box's face.
    square = [0.0, 0.0, 2.0, 2.0, 0.0]
    for x, expected in ((1 + r, False), (1 + r - 1e-3, True), (1 + r + 1e-3, False)):
        assert _both_ways(square, [x, 0.0, 2.0, 2.0, np.pi / 4]) is expected


def test_zero_size_boxes_never_overlap():
    # A zero-size box has zero-length projections: strictly, no overlap.
    big = [0.0, 0.0, 4.0, 2.0, 0.2]
    assert not _both_ways(big, [0.0, 0.0, 0.0, 0.0, 0.0])
    assert not _both_ways([1.0, 1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0, 0.0])
    # A zero-width (segment) box also has no area to share.
    assert not _both_ways(big, [0.0, 0.0, 3.0, 0.0, 0.0])


@pytest.mark.parametrize("batch", [(), (3,)])
def test_unwrap_angle_removes_the_2pi_jumps(batch):
    # A steady left turn through +-pi (wrapped), and its continuous truth.
    truth = 3.0 + 0.1 * np.arange(20)
    wrapped = np.asarray(geometry.wrap_angle(jnp.asarray(truth)))
    assert np.abs(np.diff(wrapped)).max() > 6.0  # the wrapped track jumps
    track = jnp.broadcast_to(jnp.asarray(wrapped), batch + (20,))
    out = np.asarray(geometry.unwrap_angle(track))
    assert out.shape == batch + (20,)
    np.testing.assert_allclose(
        out, np.broadcast_to(truth - truth[0] + wrapped[0], out.shape), atol=1e-5
    )


def _sampled_first_overlap(box_a, vel_a, box_b, vel_b, dt, num_steps):
    """The definition: an overlap test of the moved boxes at every sample."""
    taus = dt * jnp.arange(1, num_steps + 1, dtype=jnp.float32)

    def shift(box, vel):  # (..., S, 5) at every sample
        moved = vel[..., None, :] * taus[:, None]
        return box[..., None, :] + jnp.concatenate(
            [moved, jnp.zeros(moved.shape[:-1] + (3,))], -1
        )

    hits = geometry.has_overlap(shift(box_a, vel_a), shift(box_b, vel_b))
    return jnp.min(jnp.where(hits, taus, jnp.inf), -1)


def test_overlap_interval_head_on_and_parallel():
    a = jnp.array([0.0, 0.0, 4.0, 2.0, 0.0])
    b = jnp.array([10.0, 0.0, 4.0, 2.0, 0.0])
    # Closing at 4 m/s with a 6 m bumper gap: overlap for t in (1.5, 3.5).
    enter, exit_ = geometry.overlap_interval(a, jnp.zeros(2), b, jnp.array([-4.0, 0.0]))
    assert float(enter) == pytest.approx(1.5) and float(exit_) == pytest.approx(3.5)
    # Side by side in the next lane, same velocity: never.
    c = jnp.array([0.0, 3.0, 4.0, 2.0, 0.0])
    v = jnp.array([5.0, 0.0])
    enter, exit_ = geometry.overlap_interval(a, v, c, v)
    assert float(enter) >= float(exit_)
    assert float(geometry.first_overlap_time(a, v, c, v, 0.1, 30)) == np.inf
    # Overlapping and moving together: always, so the first sample.
    d = jnp.array([1.0, 0.5, 4.0, 2.0, 0.3])
    assert float(geometry.first_overlap_time(a, v, d, v, 0.1, 30)) == pytest.approx(0.1)


@pytest.mark.parametrize("num_steps", [10, 30])
def test_first_overlap_time_matches_testing_every_sample(num_steps):
    rng = np.random.default_rng(num_steps)
    n = 4000
    box_a = np.concatenate(
        [
            rng.uniform(-2, 2, (n, 2)),
            rng.uniform(0.5, 6, (n, 2)),
            rng.uniform(-4, 4, (n, 1)),
        ],
        -1,
    )
    box_b = np.concatenate(
        [
            rng.uniform(-25, 25, (n, 2)),
            rng.uniform(0.5, 6, (n, 2)),
            rng.uniform(-4, 4, (n, 1)),
        ],
        -1,
    )
    vel_a, vel_b = rng.uniform(-15, 15, (n, 2)), rng.uniform(-15, 15, (n, 2))
    vel_b[: n // 8] = vel_a[: n // 8]  # no relative motion
    vel_b[n // 8 : n // 4, 1] = vel_a[n // 8 : n // 4, 1]  # one static axis pair
    args = [jnp.asarray(x, jnp.float32) for x in (box_a, vel_a, box_b, vel_b)]
    got = jax.jit(geometry.first_overlap_time, static_argnums=(4, 5))(
        *args, 0.1, num_steps
    )
    want = _sampled_first_overlap(*args, 0.1, num_steps)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    hits = np.isfinite(np.asarray(want))
    assert 0.05 * n < hits.sum() < 0.95 * n  # both outcomes are exercised


def _argmin_cases() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 5, (50, 37)).astype(np.float32)  # many ties
    for value in (np.nan, np.inf, -np.inf):
        x[rng.uniform(size=x.shape) < 0.05] = value
    x[3], x[4], x[5] = np.nan, np.inf, -0.0
    x[5, 3] = 0.0  # -0.0 and 0.0 tie
    return [
        x,
        rng.integers(-3, 3, (20, 9)).astype(np.int32),
        rng.uniform(size=(30, 11)) < 0.2,
        np.zeros((4, 6), bool),  # no True anywhere: index 0
    ]


@pytest.mark.parametrize("jit", [False, True])
def test_first_argmin_and_argmax_equal_jnp(jit):
    for x in _argmin_cases():
        for axis in range(x.ndim):
            for ours, theirs in (
                (geometry.first_argmin, jnp.argmin),
                (geometry.first_argmax, jnp.argmax),
            ):
                fn = jax.jit(ours, static_argnums=1) if jit else ours
                got = np.asarray(fn(jnp.asarray(x), axis))
                want = np.asarray(theirs(jnp.asarray(x), axis))
                assert got.dtype == want.dtype
                np.testing.assert_array_equal(got, want, err_msg=f"{x.dtype} {axis}")
