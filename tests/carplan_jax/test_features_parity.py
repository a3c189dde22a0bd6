"""Reference lines, map pieces, features and targets equal their reference values.

Trained checkpoints and sample-store contents depend on every bit of these
arrays, so faster code must reproduce them exactly:

* end to end: digests (sha256 of dtype, shape and bytes) of the outputs on the
  two real WOMD scenes (as the readers load them: yaws wrapped in float32),
  synthetic scenes (with their `sdc_paths` and without, so
  that the lane graph builds their lines) and hand-built scenes, as produced by
  the reference implementation with this suite's XLA settings (tests/conftest.py:
  CPU, most optimisations off) and the pinned jax / numpy. Another jax, numpy or
  XLA setting may round differently and needs new digests
  (`CARPLAN_PRINT_DIGESTS=1 pytest ... -s` prints them);
* piece by piece, in any setting: the fast squared-distance comparisons of
  `features` against the plain reduction they replace, on inputs built to sit
  exactly on their thresholds and rank boundaries (where a fused multiply-add
  rounds differently), and the gathered map pieces against the scatter
  formulation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from carplan_jax import config as C
from carplan_jax import data
from carplan_jax.features import build as F
from carplan_jax.features import distances as D
from carplan_jax.features import map_pieces as M
from carplan_jax.features import reference_lines as RL
from waymax_lite import geometry

# ---------------------------------------------------------------------------
# End to end: digests of the reference implementation's outputs.

_EXPECTED = {
    "cpu/hand_built/0/features": "232743af54895698a3ae",
    "cpu/hand_built/0/map_polylines": "0318c1e6e5dfe2554ac9",
    "cpu/hand_built/0/reference_lines": "fcf5f35a8112b269931e",
    "cpu/hand_built/0/targets": "497140ca75d9d119b229",
    "cpu/hand_built/1/features": "87373f16cd7ad660fc77",
    "cpu/hand_built/1/map_polylines": "32641de42273ca1731bb",
    "cpu/hand_built/1/reference_lines": "25384e7e83079ab1fb98",
    "cpu/hand_built/1/targets": "b47a5ec0bf691849ba41",
    "cpu/hand_built/2/features": "f7cc08ef2e9950afbdff",
    "cpu/hand_built/2/map_polylines": "0abc7837e6a8b52356eb",
    "cpu/hand_built/2/reference_lines": "9c329128c4bb1f56eed7",
    "cpu/hand_built/2/targets": "e673f40c95cd1c67b9ec",
    "cpu/synthetic/0/features": "4813d9ec6f14bafc95cf",
    "cpu/synthetic/0/map_polylines": "65f85d2e964dfcda3e5d",
    "cpu/synthetic/0/reference_lines": "151c776138873f488895",
    "cpu/synthetic/0/targets": "bf8add06e85ba7140c79",
    "cpu/synthetic/1/features": "d0ff2447acec4c0db3ec",
    "cpu/synthetic/1/map_polylines": "92d8255c9a336f2ea4c3",
    "cpu/synthetic/1/reference_lines": "54cb7da89e28a2096040",
    "cpu/synthetic/1/targets": "d726c3dc3e155036f665",
    "cpu/synthetic/2/features": "d77f9fbbd659f43c0ab1",
    "cpu/synthetic/2/map_polylines": "e4a2bb6477569849caa4",
    "cpu/synthetic/2/reference_lines": "d04563a9fa0c50774e82",
    "cpu/synthetic/2/targets": "8307de50841948d27ca2",
    "cpu/synthetic_lane_graph/0/features": "1a9cd976523ca36ab876",
    "cpu/synthetic_lane_graph/0/map_polylines": "65f85d2e964dfcda3e5d",
    "cpu/synthetic_lane_graph/0/reference_lines": "2c46e93187b2cb21e76a",
    "cpu/synthetic_lane_graph/0/targets": "b1cdb196ba0779e61cd0",
    "cpu/synthetic_lane_graph/1/features": "97a147a38b0c95c28def",
    "cpu/synthetic_lane_graph/1/map_polylines": "92d8255c9a336f2ea4c3",
    "cpu/synthetic_lane_graph/1/reference_lines": "9905797ab12f2ce4ef49",
    "cpu/synthetic_lane_graph/1/targets": "daf865af55a480f1be57",
    "cpu/synthetic_lane_graph/2/features": "7834acd0327de31c4a09",
    "cpu/synthetic_lane_graph/2/map_polylines": "e4a2bb6477569849caa4",
    "cpu/synthetic_lane_graph/2/reference_lines": "32146a6aa60cf7a3d705",
    "cpu/synthetic_lane_graph/2/targets": "ffea7aebebcc68133ed8",
    "cpu/womd/0/features": "b7249808dac4a034c6cc",
    "cpu/womd/0/map_polylines": "c4042a1298b1b58425f5",
    "cpu/womd/0/reference_lines": "51e9e4cb40bbc6359f88",
    "cpu/womd/0/targets": "f68f447bf8a0c0b8103a",
    "cpu/womd/1/features": "61ea69207b26cb9e1c0c",
    "cpu/womd/1/map_polylines": "e381d17bc1275c195dc4",
    "cpu/womd/1/reference_lines": "008baac293c5bade21e5",
    "cpu/womd/1/targets": "730ae6da1fb8e5398397",
    "tiny/hand_built/0/features": "9eb2c3e36c958882025d",
    "tiny/hand_built/0/map_polylines": "3239f180cad675324cd6",
    "tiny/hand_built/0/reference_lines": "aebe98e694e7627ac717",
    "tiny/hand_built/0/targets": "81effaa4563413f4c290",
    "tiny/hand_built/1/features": "d23e4ed76ee0550354ef",
    "tiny/hand_built/1/map_polylines": "d7fdfa5ed2eb5d2039d3",
    "tiny/hand_built/1/reference_lines": "91add7edb4157ef3d295",
    "tiny/hand_built/1/targets": "12b08f2ef40804d7c351",
    "tiny/hand_built/2/features": "6579010df006481718c0",
    "tiny/hand_built/2/map_polylines": "e6d2abb1ba720871f9c7",
    "tiny/hand_built/2/reference_lines": "9bb965fd20cf38af0818",
    "tiny/hand_built/2/targets": "e131bbb1dbb8f0dff780",
    "tiny/synthetic/0/features": "3d752e3554c3ea9df75d",
    "tiny/synthetic/0/map_polylines": "22794629be12cac2644e",
    "tiny/synthetic/0/reference_lines": "bf2b7d69fd8a5afdf21b",
    "tiny/synthetic/0/targets": "8fb7d208267df66cffc6",
    "tiny/synthetic/1/features": "d9ca4b0082bb70542e57",
    "tiny/synthetic/1/map_polylines": "cc0011b4fce3cdd61cee",
    "tiny/synthetic/1/reference_lines": "57b18e7015b6cf8de3db",
    "tiny/synthetic/1/targets": "4b2c540a0697c1e6772f",
    "tiny/synthetic/2/features": "701bab84765a4934c7ed",
    "tiny/synthetic/2/map_polylines": "abff83822ea463b8e505",
    "tiny/synthetic/2/reference_lines": "d180a130c76201ce6d30",
    "tiny/synthetic/2/targets": "127df5b6b54eead02532",
    "tiny/synthetic_lane_graph/0/features": "248501c52191d499bbc6",
    "tiny/synthetic_lane_graph/0/map_polylines": "22794629be12cac2644e",
    "tiny/synthetic_lane_graph/0/reference_lines": "41b8cad6a351d0b3411e",
    "tiny/synthetic_lane_graph/0/targets": "4359d23ebcccf1bca31a",
    "tiny/synthetic_lane_graph/1/features": "bfe3021b03ff2032791e",
    "tiny/synthetic_lane_graph/1/map_polylines": "cc0011b4fce3cdd61cee",
    "tiny/synthetic_lane_graph/1/reference_lines": "10642b3afb28388a7d9a",
    "tiny/synthetic_lane_graph/1/targets": "844933ea03a577c66787",
    "tiny/synthetic_lane_graph/2/features": "9fb8c18d7ce1dbc06e6e",
    "tiny/synthetic_lane_graph/2/map_polylines": "abff83822ea463b8e505",
    "tiny/synthetic_lane_graph/2/reference_lines": "000503c3c2c9990e2acb",
    "tiny/synthetic_lane_graph/2/targets": "6feeff9831659d2b6dc9",
    "tiny/womd/0/features": "0024ab9e06f8342933ff",
    "tiny/womd/0/map_polylines": "3ffab46198e8978e82ce",
    "tiny/womd/0/reference_lines": "6bfb40c9790e5a5cd7bb",
    "tiny/womd/0/targets": "a71279d64fb7f434a7ef",
    "tiny/womd/1/features": "1cd528c657a1c1c4aa12",
    "tiny/womd/1/map_polylines": "8fdaf4236b6afdf26a83",
    "tiny/womd/1/reference_lines": "e15f2cca5a10a643b801",
    "tiny/womd/1/targets": "6cb67708c70b33c79afa",
}


# CPUs with AVX-512: XLA:CPU's code rounds differently in one synthetic scene
# (its reference lines, built on the host, are equal; the features and targets
# computed from them in XLA are not).
_EXPECTED_AVX512 = {
    "cpu/synthetic_lane_graph/0/features": "55fea8e5358eb918906a",
    "cpu/synthetic_lane_graph/0/targets": "5c9b8a3cd12b64228913",
}


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def _without_sdc_paths(state):
    paths = state.sdc_paths
    return state.replace(sdc_paths=paths.replace(valid=np.zeros_like(paths.valid)))


def _scene_sets(example_path=None, scenario_path=None) -> dict[str, list]:
    """Equal-shape scene groups (one `SampleBuilder` batch each)."""
    synthetic = [jax.tree.map(np.asarray, s) for s in data.generate_states(range(3))]
    sets = {
        "synthetic": synthetic,
        "synthetic_lane_graph": [_without_sdc_paths(s) for s in synthetic],
        "hand_built": [
            scenes.make_scene(),
            scenes.make_scene(yaw=0.7, offset=(1234.0, -567.0)),
            scenes.make_scene(yaw=-2.0, speed=4.0),
        ],
    }
    if example_path is not None:
        from waymax_lite import io  # noqa: PLC0415

        sets["womd"] = [
            jax.tree.map(np.asarray, next(iter(io.load_womd(str(p)))))
            for p in (example_path, scenario_path)
        ]
    return sets


def _digests(sets: dict[str, list], config_name: str) -> dict[str, str]:
    fc = C.load_config(config_name).features
    prepare = jax.jit(jax.vmap(lambda s: M.prepare_map_polylines(s, fc)))
    out = {}
    for name, states in sets.items():
        items = data.SampleBuilder(fc, chunk=len(states), fixed_chunk=True)(states)
        pieces = prepare(data.stack(states))
        for i, state in enumerate(states):
            key = f"{config_name}/{name}/{i}"
            take = lambda tree, i=i: jax.tree.map(lambda x: np.asarray(x)[i], tree)
            out[f"{key}/reference_lines"] = _digest(RL.build_reference_lines(state, fc))
            out[f"{key}/map_polylines"] = _digest(take(pieces))
            out[f"{key}/features"] = _digest(take(items.features))
            out[f"{key}/targets"] = _digest(take(items.targets))
    return out


@pytest.mark.womd
@pytest.mark.parametrize("config_name", ["cpu", "tiny"])
def test_outputs_equal_the_reference_implementation(
    config_name, womd_example_path, womd_scenario_path
):
    got = _digests(_scene_sets(womd_example_path, womd_scenario_path), config_name)
    if os.environ.get("CARPLAN_PRINT_DIGESTS"):
        for k, v in sorted(got.items()):
            print(f'    "{k}": "{v}",')
    expected = {**_EXPECTED, **(_EXPECTED_AVX512 if _has_avx512() else {})}
    want = {k: v for k, v in expected.items() if k.startswith(f"{config_name}/")}
    assert sorted(got) == sorted(want)
    wrong = sorted(k for k in got if got[k] != want[k])
    assert not wrong, f"outputs differ from the reference implementation: {wrong}"


# ---------------------------------------------------------------------------
# Piece by piece: the fast comparisons against the plain reduction.


def _plain_min_sq_dist(points, targets, valid):
    d2 = jnp.sum((points[:, None, :] - targets[None]) ** 2, -1)
    return jnp.where(valid[None], d2, D.BIG).min(-1)


@pytest.fixture(params=["as_compiled", "rounded_apart"])
def fast_rounding(request, monkeypatch):
    """The fast squared distances as XLA computes them, or pushed apart.

    XLA may or may not fuse the fast sums into multiply-adds (it depends on the
    backend and its settings); "rounded_apart" moves every fast value by up to
    2**-22 (relative) from the exact one, the worst case the comparisons must
    survive, so that a comparison trusting the fast value fails these tests.
    """
    if request.param == "rounded_apart":
        exact = D.sq_dist_exact

        def apart(a, b):
            d2 = exact(a, b)
            bits = jax.lax.bitcast_convert_type(d2, jnp.int32)
            return d2 * (1 + 2.0**-22 * ((bits % 3) - 1).astype(d2.dtype))

        monkeypatch.setattr(D, "sq_dist_fast", apart)
    return request.param


def _cloud(seed: int, n: int, scale: float = 150.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, 2)) * scale).astype(np.float32)


def test_near_any_equals_the_plain_reduction_on_its_threshold(fast_rounding):
    points, targets = _cloud(0, 4000), _cloud(1, 91, 30.0)
    valid = np.arange(91) % 7 != 3
    exact = np.asarray(jax.jit(_plain_min_sq_dist)(points, targets, valid))
    # Thresholds equal to some points' exact values: those points are exactly on
    # the boundary, where a differently rounded value would flip the answer.
    for radius2 in np.sort(exact)[[100, 1000, 2500]]:
        near = jax.jit(lambda p, t, v, r=float(radius2): D.near_any(p, t, v, r))(
            points, targets, valid
        )
        np.testing.assert_array_equal(np.asarray(near), exact <= radius2)
        assert (exact == radius2).any()


@pytest.mark.parametrize("layout", ["prefix", "scattered", "all_invalid"])
def test_resampling_sort_equals_a_stable_argsort(layout):
    """The arc-length keys of `_resample_line`, with ties (zero-length segments),
    the ulp steps back of XLA's cumulative sum and invalid points anywhere."""
    rng = np.random.default_rng(3)
    n = 400
    seg = (rng.uniform(0, 2, (32, n)) ** 3).astype(np.float32)
    seg[seg < 0.3] = 0.0  # many zero-length segments
    valid = np.ones((32, n), bool)
    if layout == "prefix":
        valid &= np.arange(n) < rng.integers(1, n, (32, 1))
    elif layout == "scattered":
        valid &= rng.uniform(size=(32, n)) < 0.8
    else:
        valid[:] = False

    arc = np.cumsum(np.where(valid, seg, 0.0), -1, dtype=np.float32)
    # XLA's cumulative sum can step back by an ulp across a zero-length segment.
    back = (seg == 0) & (rng.uniform(size=seg.shape) < 0.5)
    arc = np.where(back, np.nextafter(arc, np.float32(-np.inf)), arc)
    s_max = np.max(np.where(valid, arc, -1.0), -1, keepdims=True)
    key = np.where(valid, arc, s_max + 1e6 + np.arange(n, dtype=np.float32))
    key = jnp.asarray(key.astype(np.float32))
    if layout == "prefix":  # the case the fast path is for
        assert int((jnp.diff(key, axis=-1) < 0).sum()) > 100
    payload = jnp.asarray(rng.normal(size=(32, n)).astype(np.float32))
    order = jnp.argsort(key, -1)
    got = jax.jit(jax.vmap(F._stable_sort_nearly_sorted))(key, payload)
    np.testing.assert_array_equal(got[0], jnp.take_along_axis(key, order, -1))
    np.testing.assert_array_equal(got[1], jnp.take_along_axis(payload, order, -1))


def test_refine_recomputes_every_flagged_entry_in_chunks():
    values = jnp.arange(10.0)
    todo = jnp.asarray([1, 0, 1, 1, 0, 1, 1, 1, 0, 1], bool)
    got = D.refine(values, todo, lambda i: -i.astype(jnp.float32), chunk=3)
    want = np.where(np.asarray(todo), -np.arange(10.0), np.arange(10.0))
    np.testing.assert_array_equal(np.asarray(got), want)


@pytest.mark.parametrize("k", [5, 64, 300, 5000])
def test_ranked_values_select_the_plain_top_k_with_ties(k, fast_rounding):
    rng = np.random.default_rng(2)
    # 30 points near the first target, 600 on a 20 m ring around it (squared
    # distances a few units in the last place apart: the 64-th smallest among
    # them), 370 positions far out, each twice (exact ties).
    angle = rng.uniform(-np.pi, np.pi, 600)
    ring = 20.0 * np.stack([np.cos(angle), np.sin(angle)], -1)
    inner = rng.uniform(-5.0, 5.0, (30, 2))
    outer = np.repeat(rng.uniform(60.0, 90.0, (185, 2)), 2, 0)
    points = np.concatenate([inner, ring, outer]).astype(np.float32)
    points = points[rng.permutation(len(points))]
    targets = np.concatenate([[[0.0, 0.0]], rng.uniform(300, 400, (20, 2))])
    targets, valid = targets.astype(np.float32), np.ones(21, bool)
    keep = rng.random(len(points)) < 0.95
    exact = jnp.where(keep, _plain_min_sq_dist(points, targets, valid), D.BIG)

    def ranked(points, targets, valid, keep):
        fast = jnp.where(keep, D.min_sq_dist_fast(points, targets, valid), D.BIG)
        return D.exact_where_ranked(
            fast, k, lambda i: _plain_min_sq_dist(points[i], targets, valid)
        )

    d2 = jax.jit(ranked)(points, targets, valid, keep)
    pad = lambda x: jnp.concatenate([x, jnp.full((max(k - x.shape[0], 0),), D.BIG)])
    assert len(points) < 5000
    got_v, got_i = jax.lax.top_k(-pad(d2), k)
    want_v, want_i = jax.lax.top_k(-pad(exact), k)
    np.testing.assert_array_equal(np.asarray(got_i), np.asarray(want_i))
    np.testing.assert_array_equal(np.asarray(got_v), np.asarray(want_v))


def _plain_pieces_on_route(center, is_lane, reference_lines, stored_xy):
    route = reference_lines.valid & reference_lines.on_route
    seg = jnp.concatenate(
        [stored_xy[:, 1:] - stored_xy[:, :-1], stored_xy[:, -1:] - stored_xy[:, -2:-1]],
        1,
    )
    pts = stored_xy.reshape(-1, 2)
    head = jnp.arctan2(seg[..., 1], seg[..., 0]).reshape(-1)
    d2 = jnp.sum((center[:, None, :2] - pts[None]) ** 2, -1)
    dh = jnp.abs(geometry.wrap_angle(center[:, None, 2] - head[None]))
    hit = route.reshape(-1)[None] & (d2 <= F._ON_ROUTE_DIST**2) & (dh <= np.pi / 4)
    return is_lane & hit.any(-1)


def test_pieces_on_route_equal_the_plain_reduction_at_the_distance_limit(
    fast_rounding,
):
    rng = np.random.default_rng(5)
    num_lines, num_q = 4, 60
    s = np.arange(num_q, dtype=np.float32)
    lines = np.stack(
        [np.stack([s, np.full_like(s, 3.5 * i) + 0.01 * s * i], -1) for i in range(4)]
    ).astype(np.float32)
    # Piece middles at exactly 1.5 m (in float32) from line points, and jittered.
    base = lines[rng.integers(0, num_lines, 200), rng.integers(0, num_q, 200)]
    angle = rng.uniform(-np.pi, np.pi, 200)
    offset = np.stack([np.cos(angle), np.sin(angle)], -1) * 1.5
    offset *= 1 + rng.integers(-3, 4, (200, 1)) * 1e-7
    xy = (base + offset).astype(np.float32)
    heading = rng.normal(0.0, 0.6, 200).astype(np.float32)
    center = np.concatenate([xy, heading[:, None]], -1)
    is_lane = rng.random(200) < 0.9
    paths = RL.build_reference_lines(scenes.make_scene(), C.FeatureConfig())
    paths = jax.tree.map(lambda x: np.asarray(x)[:num_lines, :num_q], paths)
    on_route = np.array([[True], [False], [True], [True]])
    paths = paths.replace(valid=np.ones((num_lines, num_q), bool), on_route=on_route)
    got = jax.jit(lambda *a: F._pieces_on_route(*a))(center, is_lane, paths, lines)
    want = jax.jit(_plain_pieces_on_route)(center, is_lane, paths, lines)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert 20 < int(np.asarray(want).sum()) < 180  # both outcomes occur


def _scatter_map_polylines(state, config):
    """`prepare_map_polylines` as scatters (the formulation it replaces)."""
    rg = state.roadgraph_points
    num_p = config.points_per_polyline
    cls = M._map_class(rg.types)
    xy = rg.xy
    sdc = state.object_metadata.sdc_index
    log = state.log_trajectory
    near = _plain_min_sq_dist(xy, log.xy[sdc], log.valid[sdc]) <= config.radius**2
    valid = rg.valid & (cls >= 0) & near
    same_prev = (
        (rg.ids[1:] == rg.ids[:-1])
        & (rg.types[1:] == rg.types[:-1])
        & valid[1:]
        & valid[:-1]
    )
    same_prev = jnp.concatenate([jnp.zeros((1,), bool), same_prev])
    same_next = jnp.concatenate([same_prev[1:], jnp.zeros((1,), bool)])
    idx = jnp.arange(rg.num_points)
    is_start = valid & ~same_prev
    start_idx = jax.lax.cummax(jnp.where(is_start, idx, -1))
    pos = idx - start_idx
    step = num_p - 1
    is_boundary = valid & (is_start | (pos % step == 0))
    piece = jnp.cumsum(is_boundary) - 1
    slot = pos % step
    nxt = jnp.concatenate([xy[1:], xy[-1:]], 0)
    vec = jnp.where(same_next[:, None], nxt - xy, 0.0)
    n = config.max_map_pieces
    piece = jnp.where(valid, piece, n)
    out_xy = jnp.zeros((n, num_p, 2), jnp.float32).at[piece, slot].set(xy, mode="drop")
    out_vec = (
        jnp.zeros((n, num_p, 2), jnp.float32).at[piece, slot].set(vec, mode="drop")
    )
    out_valid = jnp.zeros((n, num_p), bool).at[piece, slot].set(valid, mode="drop")
    second = jnp.where(is_boundary & same_prev, piece - 1, n)
    out_xy = out_xy.at[second, step].set(xy, mode="drop")
    out_vec = out_vec.at[second, step].set(vec, mode="drop")
    out_valid = out_valid.at[second, step].set(valid, mode="drop")
    first = jnp.where(is_boundary, piece, n)
    return M.MapPolylines(
        xy=out_xy,
        vec=out_vec,
        valid=out_valid,
        cls=jnp.full((n,), -1, jnp.int32).at[first].set(cls, mode="drop"),
        lane_id=jnp.full((n,), -1, jnp.int32).at[first].set(rg.ids, mode="drop"),
    )


@pytest.mark.parametrize(
    "points_per_polyline, max_map_pieces, radius",
    [(20, 1024, 120.0), (2, 1536, 120.0), (5, 64, 60.0), (7, 400, 35.0)],
)
def test_gathered_map_pieces_equal_the_scatter_formulation(
    points_per_polyline, max_map_pieces, radius
):
    fc = dataclasses.replace(
        C.FeatureConfig(),
        points_per_polyline=points_per_polyline,
        max_map_pieces=max_map_pieces,
        num_polylines=min(64, max_map_pieces),
        radius=radius,
    )
    states = [scenes.make_scene(yaw=0.3), data.generate_states([7])[0]]
    for state in states:
        state = jax.tree.map(jnp.asarray, state)
        got = jax.jit(M.prepare_map_polylines, static_argnums=1)(state, fc)
        want = jax.jit(_scatter_map_polylines, static_argnums=1)(state, fc)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(np.asarray(want.valid).any(-1).sum()) > 10
