"""Features, targets and reference lines on hand-built and real WOMD scenes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scenes
from conftest import jit_item as _item  # noqa: E402

from carplan_jax import features as F
from carplan_jax import types
from carplan_jax.features import reference_lines as RL
from carplan_jax.training import drivable

_feats = jax.jit(F.build_features, static_argnums=2)


def _finite(tree):
    return all(
        bool(np.isfinite(np.asarray(x, np.float64)).all())
        for x in jax.tree.leaves(tree)
    )


def test_shapes_and_masks(tiny_item, tiny_cfg):
    fc = tiny_cfg.features
    f, tg = tiny_item.features, tiny_item.targets
    assert f.agent_pos.shape == (fc.num_agents, fc.num_history, 2)
    assert f.map_pos.shape == (fc.num_polylines, fc.points_per_polyline, 2)
    assert f.ref_pos.shape == (fc.num_ref_lines, fc.ref_points, 2)
    assert tg.av_future.shape == (fc.num_future, 5)
    assert tg.disp_map.shape == (fc.num_polylines, fc.num_future, 2)
    assert bool(f.agent_mask.all()) and bool(f.map_mask.all())
    assert int(f.ref_mask.sum()) == 1 and bool(f.ref_on_route[0])
    # The late-appearing agent has invalid early history frames, zero-filled.
    assert bool((~f.agent_valid).any())
    assert (
        float(jnp.abs(jnp.where(f.agent_valid[..., None], 0, f.agent_pos)).max()) == 0
    )
    assert _finite(tiny_item)


def test_av_frame_and_targets(tiny_item):
    f, tg = tiny_item.features, tiny_item.targets
    np.testing.assert_allclose(f.av_state[:3], 0.0)
    np.testing.assert_allclose(f.av_state[3], 10.0, atol=1e-4)  # speed
    # AV drives straight along +x at 10 m/s: future (1 m per step, 0, 0).
    steps = np.arange(1, 81)
    np.testing.assert_allclose(tg.av_future[:, 0], steps * 1.0, atol=1e-3)
    np.testing.assert_allclose(tg.av_future[:, 1:3], 0.0, atol=1e-4)
    np.testing.assert_allclose(tg.av_future[:, 3], 10.0, atol=1e-4)
    # Reference line: along +x from the AV, spacing 4 m.
    np.testing.assert_allclose(f.ref_pos[0, :, 1], 0.0, atol=1e-3)
    np.testing.assert_allclose(f.ref_pos[0, :, 0], np.arange(12) * 4.0, atol=1e-3)
    # DPE targets = element position - AV position.
    a = 0
    expect = tg.agent_future[a, :, :2] - tg.av_future[:, :2]
    np.testing.assert_allclose(tg.disp_agent[a], expect, atol=1e-4)
    np.testing.assert_allclose(
        tg.disp_map[0], f.map_center[0, :2] - tg.av_future[:, :2], atol=1e-4
    )


def test_invariant_to_global_pose(tiny_cfg, tiny_item):
    st = scenes.make_scene(yaw=0.7, offset=(1234.0, -567.0))
    rl = RL.build_reference_lines(st, tiny_cfg.features)
    item = _item(st, rl, tiny_cfg.features)
    # The road-edge samples kept for the drivable-area loss tie in distance on
    # this symmetric road, so which of them fill the slots is arbitrary: compare
    # the other fields directly and the edges with room for all of them.
    edge_names = ("edge_xy", "edge_dir", "edge_dir_prev", "edge_valid")
    strip = lambda b: b.replace(
        targets=b.targets.replace(**{n: np.zeros(1) for n in edge_names})
    )
    for a, b in zip(
        jax.tree.leaves(strip(item)), jax.tree.leaves(strip(tiny_item)), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-3)
    fc = dataclasses.replace(tiny_cfg.features, num_edge_points=512)
    st0 = scenes.make_scene()
    a = _item(st, RL.build_reference_lines(st, fc), fc)
    b = _item(st0, RL.build_reference_lines(st0, fc), fc)
    assert int(a.targets.edge_valid.sum()) == int(b.targets.edge_valid.sum()) == 500
    # x on the edge samples (2 m apart): the distance is to the nearest sample
    gx, gy = np.meshgrid(np.arange(-4.0, 31.0, 2.0), np.linspace(-7, 7, 8))
    grid = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1), jnp.float32)
    sd = lambda b: np.asarray(
        drivable.signed_distance(grid, *(getattr(b.targets, n) for n in edge_names))
    )
    np.testing.assert_allclose(sd(a), sd(b), atol=2e-2)
    np.testing.assert_allclose(
        np.abs(sd(b)), np.abs(np.abs(grid[:, 1]) - 5.25), atol=0.05
    )


def test_traffic_light_on_lane_piece(tiny_cfg):
    st = scenes.make_scene()
    fc = tiny_cfg.features.__class__(num_polylines=64, points_per_polyline=5)
    rl = RL.build_reference_lines(st, fc)
    f = _feats(st, rl, fc)
    # Lane 102 (y = -3.5, x in [0, 50]) has a red light in the scene.
    tl = np.asarray(f.map_tl)
    assert (tl == types.TL_STOP).any()
    assert set(np.unique(tl)) <= {types.TL_NONE, types.TL_STOP, types.TL_GO}


def test_map_pieces_cut(scene, tiny_cfg):
    mp = F.prepare_map_polylines(scene, tiny_cfg.features)
    n = np.asarray(mp.valid.sum(-1))
    ok = np.asarray(mp.cls) >= 0
    assert ok.sum() > 10
    assert n[ok].max() == tiny_cfg.features.points_per_polyline
    assert (n[~ok] == 0).all()
    # Consecutive pieces of one lane share their boundary point.
    xy = np.asarray(mp.xy)
    first_lane = np.flatnonzero(ok & (np.asarray(mp.cls) == types.MAP_LANE))[:2]
    np.testing.assert_allclose(xy[first_lane[0], -1], xy[first_lane[1], 0])


def test_scene_without_lanes_has_no_reference_line(tiny_cfg):
    st = scenes.make_scene(with_lanes=False)
    rl = RL.build_reference_lines(st, tiny_cfg.features)
    assert not np.asarray(rl.valid).any()
    item = _item(st, rl, tiny_cfg.features)
    f, tg = item.features, item.targets
    assert not bool(f.ref_mask.any())
    assert _finite(f)
    assert float(tg.ref_projection.min()) > 1e8  # invalid


def test_lane_graph_follows_successors(tiny_cfg):
    st = scenes.make_scene()
    rl = RL.build_reference_lines(st, tiny_cfg.features)
    valid = np.asarray(rl.valid)
    assert valid[0].sum() == tiny_cfg.features.stored_ref_points  # 200 m chained
    y = np.asarray(rl.y)[0][valid[0]]
    np.testing.assert_allclose(y, 0.0, atol=1e-5)
    assert bool(np.asarray(rl.on_route)[0, 0])


@pytest.mark.womd
def test_real_womd_scene(womd_example_path, tiny_cfg):
    from carplan_jax import config as C
    from waymax_lite import io

    fc = C.load_config("paper").features
    st = next(iter(io.load_womd(str(womd_example_path))))
    rl = RL.build_reference_lines(st, fc)
    assert np.asarray(rl.valid).any(-1).sum() >= 1
    item = _item(st, rl, fc)
    f = item.features
    assert _finite(item)
    np.testing.assert_allclose(f.av_state[:3], 0.0)
    assert bool(f.ref_mask.any())
    assert int(f.agent_mask.sum()) > 10 and int(f.map_mask.sum()) > 50
    # AV at the origin heading +x: its first future step is just ahead.
    fut = np.asarray(item.targets.av_future)
    assert 0.0 < fut[0, 0] < 2.0 and abs(fut[0, 1]) < 0.5 and abs(fut[0, 2]) < 0.2
    # Heading +x: the AV's logged history lies behind it (x < 0).
    sdc = int(np.argmax(np.asarray(st.object_metadata.is_sdc)))
    log = st.log_trajectory
    xy = np.stack([np.asarray(log.x), np.asarray(log.y)], -1)  # (A, 91, 2)
    origin, yaw = xy[sdc, 10], float(np.asarray(log.yaw)[sdc, 10])
    c, s = np.cos(yaw), np.sin(yaw)
    to_av = lambda p: (p - origin) @ np.array([[c, -s], [s, c]])
    assert (to_av(xy[sdc, :10])[:, 0] < 0).all()
    # Each agent's feature history is its logged frames 0..10 in that AV frame,
    # oldest first, current last; invalid frames are zero.
    h = fc.num_history
    idx, pos, valid = (
        np.asarray(x) for x in (f.agent_index, f.agent_pos, f.agent_valid)
    )
    assert (idx[f.agent_mask] != sdc).all()
    checked = 0
    for i in np.flatnonzero(idx >= 0):
        a = idx[i]
        want_valid = np.asarray(log.valid)[a, 11 - h : 11]
        np.testing.assert_array_equal(valid[i], want_valid)
        want = to_av(xy[a, 11 - h : 11])
        np.testing.assert_allclose(pos[i][want_valid], want[want_valid], atol=2e-2)
        np.testing.assert_array_equal(pos[i][~want_valid], 0.0)
        checked += 1
    assert checked > 10
