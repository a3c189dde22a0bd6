"""Synthetic scenario generator: determinism, layouts, WOMD layout conventions."""

import functools

import jax
import numpy as np
import pytest

from waymax_lite import datatypes, metrics
from waymax_lite import synthetic as S
from waymax_lite.synthetic import layouts, splits, traffic

CFG = S.SyntheticConfig()


@functools.cache
def _flat(split, index, cfg=CFG):
    return S.generate_flat(split, index, cfg)


@functools.cache
def _layout_scene(layout):
    cfg = S.SyntheticConfig(layouts=((layout, 1.0),))
    return S.generate_flat("synthetic-train", 3, cfg)


def _leaves(flat):
    out = {}
    for k, v in flat.items():
        if isinstance(v, dict):
            out.update({f"{k}/{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def test_same_index_is_bit_identical():
    a, ia = S.generate_flat("synthetic-val", 5)
    b, ib = S.generate_flat("synthetic-val", 5)
    la, lb = _leaves(a), _leaves(b)
    assert la.keys() == lb.keys()
    for k in la:
        assert la[k].dtype == lb[k].dtype and np.array_equal(la[k], lb[k]), k
    assert ia.layout == ib.layout and ia.intention == ib.intention


def test_different_indices_and_splits_differ():
    a, _ = _flat("synthetic-val", 0)
    b, _ = _flat("synthetic-val", 1)
    c, _ = _flat("synthetic-train", 0)
    assert not np.array_equal(a["log"]["x"], b["log"]["x"])
    assert not np.array_equal(a["log"]["x"], c["log"]["x"])
    assert S.scenario_id("synthetic-val", 0) != S.scenario_id("synthetic-train", 0)


def test_split_seeds_disjoint_and_bounds():
    seeds = [sp.seed for sp in S.SPLITS.values()]
    assert len(set(seeds)) == len(seeds)
    assert S.get_split("synthetic-val").size == 1000
    assert S.get_split("synthetic-train").size is None
    with pytest.raises(IndexError):
        splits.scenario_rng("synthetic-val", 1000)
    with pytest.raises(ValueError):
        S.get_split("nope")
    # the random streams of val and train scenes differ
    v = splits.scenario_rng("synthetic-val", 7).random(4)
    t = splits.scenario_rng("synthetic-train", 7).random(4)
    assert not np.array_equal(v, t)
    assert len(S.scenario_id("synthetic-train", 10**12)) <= datatypes.SCENARIO_ID_LEN


@pytest.mark.parametrize("layout", layouts.LAYOUTS)
def test_each_layout_generates_and_validates(layout):
    flat, info = _layout_scene(layout)
    assert info.layout == layout
    state = S.state_from_flat(flat)
    state.validate()
    assert state.log_trajectory.shape == (CFG.max_num_objects, 91)
    assert int(state.timestep) == 10
    meta = flat["meta"]
    assert meta["is_sdc"].sum() == 1
    assert meta["is_modeled"][meta["is_sdc"]].all()
    assert 1 <= meta["is_modeled"].sum() <= 8
    rg = flat["roadgraph"]
    types = set(rg["types"][rg["valid"]].tolist())
    assert {2, 15} <= types or {1, 15} <= types
    if layout == "four_way":
        assert flat["lights"]["valid"].any()
    if layout == "t_junction":
        assert 17 in types


def test_validity_masks_and_sentinels():
    flat, _ = _flat("synthetic-val", 2)
    log, meta = flat["log"], flat["meta"]
    v = log["valid"]
    sdc = np.argmax(meta["is_sdc"])
    assert v[sdc].all()
    for k in ("x", "y", "yaw", "vel_x", "vel_y"):
        assert (log[k][~v] == -1).all(), k
    assert (
        log["timestamp_micros"][v]
        == np.broadcast_to(np.arange(91) * 100000, v.shape)[v]
    ).all()
    real = meta["is_valid"]
    assert (v.any(1) == real).all()
    # constant sizes for real tracks; -1 for padding
    assert (np.ptp(log["length"][real], axis=1) == 0).all()
    assert (log["length"][~real] == -1).all()
    assert set(np.unique(meta["object_types"][real])) <= {1, 2, 3}
    assert (np.abs(log["yaw"][v]) <= np.pi).all()


def test_objects_enter_and_leave():
    enter = leave = 0
    for k in range(6):
        flat, _ = _flat("synthetic-val", k)
        v = flat["log"]["valid"][flat["meta"]["is_valid"]]
        enter += int((~v[:, 0] & v.any(1)).sum())
        leave += int((~v[:, -1] & v.any(1)).sum())
    assert enter > 0 and leave > 0


def test_roadgraph_conventions():
    flat, _ = _flat("synthetic-val", 0)
    rg = flat["roadgraph"]
    n = rg["valid"].sum()
    assert rg["valid"][:n].all() and not rg["valid"][n:].any()
    ids, types = rg["ids"][:n], rg["types"][:n]
    xy = np.stack([rg["x"], rg["y"]], -1)[:n]
    d = np.stack([rg["dir_x"], rg["dir_y"]], -1)[:n]
    # polylines are contiguous runs; ids unique per run
    starts = np.nonzero(np.concatenate([[True], ids[1:] != ids[:-1]]))[0]
    assert len(starts) == len(np.unique(ids))
    ends = np.concatenate([starts[1:] - 1, [n - 1]])
    assert np.allclose(d[ends], 0.0)
    inner = np.setdiff1d(np.arange(n), ends)
    norm = np.linalg.norm(d[inner], axis=1)
    assert np.allclose(norm, 1.0, atol=1e-5)
    step = xy[inner + 1] - xy[inner]
    assert np.allclose(
        step / np.linalg.norm(step, axis=1, keepdims=True), d[inner], atol=1e-4
    )
    sp = np.linalg.norm(step, axis=1)
    assert np.median(sp[np.isin(types[inner], (15, 16))]) == pytest.approx(
        1.0, abs=0.05
    )
    # one type per polyline
    for s, e in zip(starts, ends, strict=False):
        assert len(np.unique(types[s : e + 1])) == 1


def test_road_edges_drivable_on_the_left():
    """The SDC's log is on-road (waymax_lite.metrics); past the kerb is not."""
    flat, _ = _flat("synthetic-val", 3)
    state = S.state_from_flat(flat)
    rg = state.roadgraph_points

    @jax.jit
    def sd(q):
        return metrics.signed_distance_to_road_edge(
            q, np.zeros(len(q), np.float32), rg
        )[0]

    net = _flat("synthetic-val", 3)[1].network
    lane = next(ln for ln in net.lanes if not ln.junction and ln.kind != 3)
    k = len(lane.xy) // 2
    p, h = lane.xy[k], lane.heading[k]
    right = np.array([np.sin(h), -np.cos(h)])
    far_right = p + 60.0 * right
    far_left = p - 60.0 * right
    vals = np.asarray(sd(np.stack([p, far_right, far_left]).astype(np.float32)))
    assert vals[0] < 0  # lane centre on-road
    assert vals[1] > 0 and vals[2] > 0  # beyond the kerb on either side: off-road
    off = [
        metrics.sdc_offroad(
            state.replace(sim_trajectory=state.log_trajectory, timestep=t), rg
        ).value
        for t in (10, 50, 89)
    ]
    assert not np.any(off)


def test_traffic_lights_cycle():
    flat, info = _layout_scene("four_way")
    tl = flat["lights"]
    v = tl["valid"]
    assert v.any()
    assert set(np.unique(tl["state"][v])) <= {4, 5, 6}
    assert (tl["state"][~v] == 0).all() and (tl["lane_ids"][~v] == -1).all()
    lane_ids = set(
        flat["roadgraph"]["ids"][np.isin(flat["roadgraph"]["types"], (1, 2))].tolist()
    )
    assert set(np.unique(tl["lane_ids"][v])) <= lane_ids
    # allowed transitions only: GO->CAUTION->STOP->GO
    for k in np.nonzero(v[:, 0])[0]:
        s = tl["state"][k]
        for a, b in zip(s[:-1], s[1:], strict=False):
            assert (a, b) in {(6, 6), (5, 5), (4, 4), (6, 5), (5, 4), (4, 6)}
    # split phasing: never two groups green at once, over a whole cycle
    sig = info.network.signal
    groups = [lt["group"] for lt in info.network.lights]
    for t in np.arange(0, 80, 0.5):
        green = {g for g in groups if traffic.light_state(sig, g, t) == 6}
        assert len(green) <= 1
    states = {traffic.light_state(sig, 0, t) for t in np.arange(0, 80, 0.5)}
    assert states == {4, 5, 6}


def test_paths_on_and_off():
    flat, _ = _flat("synthetic-val", 4)
    p = flat["paths"]
    assert p["valid"].any(1).sum() >= 1
    assert p["on_route"].any()
    for i in np.nonzero(p["valid"].any(1))[0]:
        arc = p["arc_length"][i][p["valid"][i]]
        assert arc[0] == 0 and (np.diff(arc) > 0).all()
    cfg = S.SyntheticConfig(include_sdc_paths=False)
    off, _ = S.generate_flat("synthetic-val", 4, cfg)
    assert not off["paths"]["valid"].any() and not off["paths"]["on_route"].any()
    assert off["paths"]["x"].shape == (cfg.num_paths, cfg.points_per_path)


def test_capacity_respected():
    cfg = S.SyntheticConfig(
        max_num_objects=6,
        max_num_rg_points=1200,
        num_traffic_lights=4,
        num_paths=2,
        points_per_path=50,
    )
    flat, info = S.generate_flat("synthetic-val", 6, cfg)
    state = S.state_from_flat(flat)
    state.validate()
    assert state.log_trajectory.shape == (6, 91)
    assert state.roadgraph_points.shape == (1200,)
    assert state.log_traffic_light.shape == (4, 91)
    assert state.sdc_paths.shape == (2, 50)
    assert flat["meta"]["is_sdc"].sum() == 1
    rg = flat["roadgraph"]
    assert np.isin(rg["types"][rg["valid"]], (15, 16)).any()


def test_batch_matches_single():
    state, infos = S.generate_batch("synthetic-val", [0, 1])
    state.validate()
    assert state.shape == (2,)
    single, _ = _flat("synthetic-val", 1)
    np.testing.assert_array_equal(
        np.asarray(state.log_trajectory.x[1]), single["log"]["x"]
    )
    assert [i.index for i in infos] == [0, 1]


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        S.SyntheticConfig(max_num_objects=0)
    with pytest.raises(ValueError):
        S.SyntheticConfig(layouts=(("nope", 1.0),))


def test_iterate_batches_serial_matches_generate_batch():
    ((state, infos),) = list(
        S.iterate_batches("synthetic-val", 2, start=4, num_batches=1)
    )
    assert state.shape == (2,) and [i.index for i in infos] == [4, 5]
    ref, _ = _flat("synthetic-val", 5)
    np.testing.assert_array_equal(
        np.asarray(state.log_trajectory.y[1]), ref["log"]["y"]
    )


def test_observation_noise_only_on_other_objects():
    clean, _ = _flat("synthetic-val", 1)
    cfg = S.SyntheticConfig(observation_noise=0.05)
    noisy, _ = S.generate_flat("synthetic-val", 1, cfg)
    sdc = np.argmax(clean["meta"]["is_sdc"])
    np.testing.assert_array_equal(noisy["log"]["x"][sdc], clean["log"]["x"][sdc])
    v = clean["log"]["valid"]
    diff = np.abs(noisy["log"]["x"] - clean["log"]["x"])[v]
    assert 0.0 < diff.max() < 0.5
    S.state_from_flat(noisy).validate()
