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
