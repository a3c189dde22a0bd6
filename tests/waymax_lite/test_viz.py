"""Tests for waymax_lite.viz on small hand-made states (and the real scene)."""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from waymax_lite import datatypes, viz

SIZE = 160
RADIUS = 20.0  # 4 px per metre at SIZE = 160


def _pixel(x, y, cx=0.0, cy=0.0, size=SIZE, radius=RADIUS):
    """(row, col) of world point (x, y) in a view centred at (cx, cy)."""
    ppm = size / (2 * radius)
    return int((cy + radius - y) * ppm), int((x - cx + radius) * ppm)


def _roadgraph(with_points=True):
    if not with_points:
        return datatypes.RoadgraphPoints.empty(0)
    xs, ys, types, ids = [], [], [], []

    def add(x, y, t, i):
        xs.extend(x)
        ys.extend(y)
        types.extend([t] * len(x))
        ids.extend([i] * len(x))

    line = np.arange(-30.0, 121.0)
    add(line, np.full_like(line, -2.0), 2, 1)  # lane centre
    add(line, np.full_like(line, 0.0 - 4.0), 6, 2)  # broken white
    add(line, np.full_like(line, 4.0), 12, 3)  # solid double yellow
    add(line, np.full_like(line, -7.0), 15, 4)  # road edge
    add([10.0, 14.0, 14.0, 10.0], [-6.0, -6.0, 6.0, 6.0], 18, 5)  # crosswalk
    add([-12.0], [8.0], 17, 6)  # stop sign
    x, y = np.asarray(xs, np.float32), np.asarray(ys, np.float32)
    d = np.stack([np.diff(x, append=x[-1]), np.diff(y, append=y[-1])], -1)
    ids = np.asarray(ids, np.int32)
    last = np.append(ids[1:] != ids[:-1], True)
    d[last] = 0.0
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    n = len(x)
    return datatypes.RoadgraphPoints(
        x=jnp.asarray(x),
        y=jnp.asarray(y),
        z=jnp.zeros(n),
        dir_x=jnp.asarray(d[:, 0]),
        dir_y=jnp.asarray(d[:, 1]),
        dir_z=jnp.zeros(n),
        types=jnp.asarray(types, jnp.int32),
        ids=jnp.asarray(ids),
        valid=jnp.ones(n, bool),
    )


def _state(with_points=True, timestep=30):
    """SDC moving +x at 1 m/step (x = t - 10); a parked car; a pedestrian.

    Object 0: vehicle parked at (0, 10). Object 1: the SDC, at (0, 0) at t=10.
    Object 2: pedestrian at (-8, -10), valid only for t < 20.
    """
    num_t = datatypes.NUM_TIMESTEPS
    t = np.arange(num_t, dtype=np.float32)
    x = np.stack([np.zeros(num_t), t - 10.0, np.full(num_t, -8.0)])
    y = np.stack([np.full(num_t, 10.0), np.zeros(num_t), np.full(num_t, -10.0)])
    valid = np.ones((3, num_t), bool)
    valid[2, 20:] = False
    f = lambda a: jnp.asarray(np.broadcast_to(a, (3, num_t)), jnp.float32)  # noqa: E731
    traj = datatypes.Trajectory(
        x=f(x),
        y=f(y),
        z=f(0.0),
        vel_x=f(np.array([[0.0], [10.0], [0.0]])),
        vel_y=f(0.0),
        yaw=f(0.0),
        valid=jnp.asarray(valid),
        timestamp_micros=jnp.zeros((3, num_t), jnp.int32),
        length=f(np.array([[4.5], [4.8], [1.0]])),
        width=f(np.array([[2.0], [2.2], [1.0]])),
        height=f(1.5),
    )
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(3, dtype=jnp.int32),
        object_types=jnp.asarray([1, 1, 2], jnp.int32),
        is_sdc=jnp.asarray([False, True, False]),
        is_modeled=jnp.zeros(3, bool),
        is_valid=jnp.ones(3, bool),
        objects_of_interest=jnp.zeros(3, bool),
        is_controlled=jnp.zeros(3, bool),
    )
    tl = datatypes.TrafficLights.empty(2)
    tl = tl.replace(
        x=jnp.full((2, num_t), 6.0).at[1].set(-6.0),
        y=jnp.full((2, num_t), -12.0),
        state=jnp.full((2, num_t), int(datatypes.TrafficLightStates.STOP), jnp.int32)
        .at[1]
        .set(int(datatypes.TrafficLightStates.GO)),
        valid=jnp.ones((2, num_t), bool),
    )
    return datatypes.make_simulator_state(
        traj, meta, _roadgraph(with_points), tl, scenario_id="toy", timestep=timestep
    )


def _render(state, **kw):
    kw.setdefault("size_px", SIZE)
    kw.setdefault("view_radius_m", RADIUS)
    return viz.render_state(state, **kw)


@pytest.fixture(scope="module")
def state():
    return _state()


@pytest.mark.parametrize("size", [64, 160])
@pytest.mark.parametrize("supersample", [1, 2])
def test_shape_dtype_and_sdc_at_centre(state, size, supersample):
    img = viz.render_state(
        state, size_px=size, view_radius_m=RADIUS, supersample=supersample
    )
    assert img.shape == (size, size, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[size // 2, size // 2], viz.SDC_COLOR)


def test_default_size_is_640(state):
    img = viz.render_state(state)
    assert img.shape == (640, 640, 3)
    np.testing.assert_array_equal(img[320, 320], viz.SDC_COLOR)


def test_changing_t_moves_the_boxes(state):
    a = _render(state, t=10, center=(0.0, 0.0), show_header=False)
    b = _render(state, t=20, center=(0.0, 0.0), show_header=False)
    # At t=10 the SDC sits at the origin, at t=20 ten metres to the right.
    np.testing.assert_array_equal(a[_pixel(0, 0)], viz.SDC_COLOR)
    assert not np.array_equal(b[_pixel(0, 0)], viz.SDC_COLOR)
    np.testing.assert_array_equal(b[_pixel(10, 0)], viz.SDC_COLOR)
    # SDC-centred: the parked car moves left in the image as the SDC advances.
    car = np.asarray(viz.OBJECT_COLORS[1])
    c10 = _render(state, t=10)
    c20 = _render(state, t=20)
    np.testing.assert_array_equal(c10[_pixel(0, 10)], car)
    np.testing.assert_array_equal(c20[_pixel(0, 10, cx=10.0)], car)
    assert not np.array_equal(c20[_pixel(0, 10)], car)


def test_default_t_is_state_timestep(state):
    np.testing.assert_array_equal(_render(state), _render(state, t=30))


def test_invalid_objects_are_hidden(state):
    ped = np.asarray(viz.OBJECT_COLORS[2])
    where = _pixel(-8, -10)
    np.testing.assert_array_equal(
        _render(state, t=15, center=(0, 0))[where], ped
    )  # valid at t=15
    assert not np.array_equal(_render(state, t=25, center=(0, 0))[where], ped)
    hidden = state.replace(
        object_metadata=state.object_metadata.replace(
            is_valid=jnp.asarray([True, True, False])
        )
    )
    assert not np.array_equal(_render(hidden, t=15, center=(0, 0))[where], ped)


def test_traffic_lights_coloured_by_state(state):
    img = _render(state, t=10, center=(0.0, 0.0))
    np.testing.assert_array_equal(img[_pixel(6, -12)], viz.LIGHT_COLORS[4])
    np.testing.assert_array_equal(img[_pixel(-6, -12)], viz.LIGHT_COLORS[6])


def test_roadgraph_is_drawn(state):
    with_rg = _render(state, t=10, center=(0.0, 0.0), show_header=False)
    without = _render(_state(with_points=False), t=10, center=(0.0, 0.0))
    # The road edge at y = -7 is black-ish; there is no roadgraph without it.
    r, c = _pixel(-18, -7)
    assert with_rg[r, c].max() < 60
    np.testing.assert_array_equal(without[r, c], viz.BACKGROUND)


@pytest.mark.parametrize("plans", ["one", "several"])
def test_plan_overlay_changes_pixels(state, plans):
    base = _render(state)
    xy = np.stack([np.linspace(20, 35, 16), np.linspace(0, 8, 16)], -1)
    if plans == "several":
        xy = np.stack([xy, xy + np.array([0.0, -8.0])])
        img = _render(state, plan_xy=xy, plan_scores=[0.2, 0.9])
    else:
        img = _render(state, plan_xy=xy)
    diff = np.any(img != base, axis=-1)
    assert diff.sum() > 50
    # Only pixels near the plan change (the view is centred on the SDC at x=20).
    rows, cols = np.nonzero(diff)
    ppm = SIZE / (2 * RADIUS)
    world = np.stack([20.0 - RADIUS + cols / ppm, RADIUS - rows / ppm], -1)
    dist = np.linalg.norm(world[:, None] - xy.reshape(-1, 2)[None], axis=-1)
    assert dist.min(axis=1).max() < 2.0


def test_bad_plans_raise(state):
    with pytest.raises(ValueError, match="plan_xy"):
        _render(state, plan_xy=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="plan_scores"):
        _render(state, plan_xy=np.zeros((2, 4, 2)), plan_scores=[1.0, 2.0, 3.0])


def test_extra_text_changes_pixels(state):
    a = _render(state, show_header=False)
    b = _render(state, show_header=False, extra_text="t=35 overlap!")
    assert np.any(a[:30] != b[:30])
    np.testing.assert_array_equal(a[40:], b[40:])


def test_batched_state_raises(state):
    batched = datatypes.stack_states([state, state])
    with pytest.raises(ValueError, match="unbatched"):
        viz.render_state(batched)
    with pytest.raises(ValueError, match="unbatched"):
        viz.render_rollout(batched)


@pytest.mark.parametrize("kind", ["zero_points", "all_invalid"])
def test_state_without_roadgraph_renders(kind):
    s = _state(with_points=False)
    if kind == "all_invalid":
        s = s.replace(roadgraph_points=datatypes.RoadgraphPoints.empty(50))
    img = _render(s, t=10)
    assert img.shape == (SIZE, SIZE, 3)
    np.testing.assert_array_equal(img[SIZE // 2, SIZE // 2], viz.SDC_COLOR)


def test_numpy_and_jax_inputs_agree(state):
    np_state = jax.tree.map(np.asarray, state)
    np.testing.assert_array_equal(_render(state), _render(np_state))


def test_use_log_and_sim_beyond_timestep(state):
    # sim is invalid after t=30: nothing is drawn at the centre, the log is.
    sim = _render(state, t=50)
    log = _render(state, t=50, use_log=True)
    assert not np.array_equal(sim[SIZE // 2, SIZE // 2], viz.SDC_COLOR)
    np.testing.assert_array_equal(log[SIZE // 2, SIZE // 2], viz.SDC_COLOR)
    with pytest.raises(ValueError, match="outside"):
        _render(state, t=91)


def test_far_away_view_renders_background(state):
    img = _render(state, t=10, center=(5000.0, 5000.0), show_header=False)
    np.testing.assert_array_equal(img[SIZE // 2, SIZE // 2], viz.BACKGROUND)


def test_roadgraph_layer_is_built_once_per_scenario(state):
    viz.clear_cache()
    _render(state, t=10)
    (layer,) = viz._LAYERS.values()
    for t in (15, 20, 30):
        _render(state, t=t)
    assert len(viz._LAYERS) == 1 and next(iter(viz._LAYERS.values())) is layer
    _render(_state(with_points=False), t=10)  # no roadgraph: nothing cached
    assert len(viz._LAYERS) == 1


def test_oversized_roadgraph_uses_a_partial_layer(state, monkeypatch):
    """With a tiny pixel budget the layer covers only the view; moving far away
    rebuilds it, and the road edge is still drawn in both frames."""
    full = {t: _render(state, t=t, use_log=True, show_header=False) for t in (10, 60)}
    monkeypatch.setattr(viz, "_MAX_LAYER_PIXELS", 1000)
    monkeypatch.setattr(viz, "_LAYERS", type(viz._LAYERS)())
    for t, sdc_x in ((10, 0.0), (60, 50.0)):
        img = _render(state, t=t, use_log=True, show_header=False)
        layer = next(iter(viz._LAYERS.values()))
        # Not the whole roadgraph (x in [-35, 125]), just around the view.
        assert layer.x0 >= sdc_x - 3 * RADIUS - 1e-3
        assert layer.x1 <= sdc_x + 3 * RADIUS + 1e-3
        r, c = _pixel(-18 + sdc_x, -7, cx=sdc_x)
        assert img[r, c].max() < 60  # road edge
        np.testing.assert_array_equal(img[SIZE // 2, SIZE // 2], viz.SDC_COLOR)
        # Same picture up to a sub-pixel shift of the crop.
        assert np.mean(np.any(img != full[t], axis=-1)) < 0.1


def test_render_rollout_frames_and_plans(state):
    frames = viz.render_rollout(state, t_start=10, every=5, size_px=SIZE)
    assert len(frames) == 5  # t = 10, 15, 20, 25, 30
    assert all(f.shape == (SIZE, SIZE, 3) and f.dtype == np.uint8 for f in frames)
    np.testing.assert_array_equal(frames[2], _render(state, t=20, view_radius_m=60.0))
    plans = np.zeros((21, 2, 8, 2)) + np.linspace(0, 30, 8)[None, None, :, None]
    with_plans = viz.render_rollout(
        state, t_start=10, plans=plans, plan_scores=np.ones((21, 2)), size_px=SIZE
    )
    assert len(with_plans) == 21
    plain = viz.render_rollout(state, t_start=10, size_px=SIZE)
    assert np.any(with_plans[0] != plain[0])
    text = viz.render_rollout(
        state, t_start=10, t_end=11, texts=lambda t: f"t={t}!", size_px=SIZE
    )
    assert np.any(text[0] != plain[0])
    full_log = viz.render_rollout(state, use_log=True, every=30, size_px=SIZE)
    assert len(full_log) == 4  # t = 0, 30, 60, 90


def test_save_gif_png_roundtrip(state, tmp_path):
    frames = viz.render_rollout(state, t_start=20, t_end=26, size_px=64)
    path = viz.save_gif(frames, tmp_path / "roll.gif", fps=5)
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(frames) == 7
        assert im.size == (64, 64)
        assert im.info["duration"] == 200
    png = viz.save_png(frames[0], tmp_path / "f.png")
    with Image.open(png) as im:
        np.testing.assert_array_equal(np.asarray(im.convert("RGB")), frames[0])
    with pytest.raises(ValueError):
        viz.save_gif([], tmp_path / "empty.gif")


@pytest.mark.skipif(
    importlib.util.find_spec("imageio_ffmpeg") is not None,
    reason="imageio-ffmpeg is installed",
)
def test_save_mp4_needs_imageio_ffmpeg(state, tmp_path):
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        viz.save_mp4([_render(state)], tmp_path / "x.mp4")


def test_compose_grid():
    a = np.full((10, 20, 3), 10, np.uint8)
    b = np.full((12, 8, 3), 200, np.uint8)
    grid = viz.compose_grid([a, b, a], cols=2, pad=2)
    assert grid.shape == (2 * 12 + 3 * 2, 2 * 20 + 3 * 2, 3)
    np.testing.assert_array_equal(grid[2:12, 2:22], a)
    np.testing.assert_array_equal(grid[2:14, 24:32], b)
    np.testing.assert_array_equal(grid[16:26, 2:22], a)
    assert (grid[16:28, 24:44] == 255).all()  # empty cell is background
    with pytest.raises(ValueError):
        viz.compose_grid([], cols=2)


def _load_real(path):
    from waymax_lite import io

    loaded = io.load_womd(path)
    if not isinstance(loaded, datatypes.SimulatorState):  # a stream of states
        loaded = next(iter(loaded))
    if loaded.shape:  # a loader may return a batch of one
        loaded = datatypes.unstack_state(loaded, 0)
    return loaded


@pytest.mark.parametrize("fixture", ["womd_example_path", "womd_scenario_path"])
def test_real_womd_scene(fixture, request, tmp_path):
    state = _load_real(request.getfixturevalue(fixture))
    img = viz.render_state(state)
    assert img.shape == (640, 640, 3)
    np.testing.assert_array_equal(img[320, 320], viz.SDC_COLOR)
    # The roadgraph is drawn: many pixels differ from the background.
    assert np.any(img != np.asarray(viz.BACKGROUND), axis=-1).mean() > 0.05
    frames = viz.render_rollout(state, use_log=True, every=30, size_px=128)
    assert len(frames) == 4
    viz.save_png(img, tmp_path / "womd.png")
