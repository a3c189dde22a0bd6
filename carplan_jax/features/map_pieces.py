"""Map pieces: the roadgraph cut into polyline pieces, once per scenario (jittable).

The roadgraph is cut into pieces of at most `points_per_polyline` points
(`prepare_map_polylines`, cheap enough to also run per step); `build_features`
keeps the M pieces nearest to the AV. Roadgraph samples of one polyline must be
contiguous in the roadgraph arrays (as in WOMD and waymax_lite's generators); a
polyline = a run of equal (id, type).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import types
from carplan_jax.config import FeatureConfig
from carplan_jax.features import distances
from waymax_lite import datatypes

# WOMD roadgraph type -> map class (-1: dropped).
_MAP_CLASS = np.full((32,), -1, np.int32)
_MAP_CLASS[0:4] = types.MAP_LANE
_MAP_CLASS[5:14] = types.MAP_ROAD_LINE
_MAP_CLASS[14:17] = types.MAP_ROAD_EDGE
_MAP_CLASS[17] = types.MAP_STOP_SIGN
_MAP_CLASS[18] = types.MAP_CROSSWALK
_MAP_CLASS[19] = types.MAP_SPEED_BUMP
_MAP_CLASS[20] = types.MAP_DRIVEWAY


@struct.dataclass
class MapPolylines:
    """Roadgraph cut into pieces, global frame (once per scenario).

    Attributes:
      xy: `(S, P, 2)` piece points.
      vec: `(S, P, 2)` vector to the next point of the same polyline.
      valid: `(S, P)` bool.
      cls: `(S,)` int32 `types.MAP_*` (-1 = empty slot).
      lane_id: `(S,)` int32 roadgraph id of the piece.
    """

    xy: jax.Array
    vec: jax.Array
    valid: jax.Array
    cls: jax.Array
    lane_id: jax.Array


def _map_class(rg_types: jax.Array) -> jax.Array:
    table = jnp.asarray(_MAP_CLASS)
    inside = (rg_types >= 0) & (rg_types < table.shape[0])
    return jnp.where(inside, table[jnp.clip(rg_types, 0, table.shape[0] - 1)], -1)


def prepare_map_polylines(
    state: datatypes.SimulatorState, config: FeatureConfig
) -> MapPolylines:
    """Cuts the roadgraph into pieces of <= `points_per_polyline` points.

    Consecutive pieces of one polyline share their boundary point. Samples
    further than `radius` from every valid logged AV position are dropped first,
    so the `max_map_pieces` slots are spent near where the AV drives; pieces
    beyond the cap are dropped (in roadgraph order).

    Args:
      state: an unbatched state.
      config: feature caps.

    Returns:
      `MapPolylines` with `S = max_map_pieces` slots.
    """
    state = jax.tree.map(jnp.asarray, state)  # numpy states (host readers) too
    rg = state.roadgraph_points
    num_p = config.points_per_polyline
    cls = _map_class(rg.types)
    xy = rg.xy
    sdc = state.object_metadata.sdc_index
    log = state.log_trajectory
    av_xy = log.xy[sdc]  # (T, 2)
    av_valid = log.valid[sdc]
    near = distances.near_any(xy, av_xy, av_valid, config.radius**2)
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
    nxt = jnp.concatenate([xy[1:], xy[-1:]], 0)
    vec = jnp.where(same_next[:, None], nxt - xy, 0.0)

    # Gathered, not scattered (scatters are slow on CPU): piece s starts at its
    # boundary sample b_s and holds b_s + j (j < P) while those stay in b_s's
    # polyline; the last, b_s + P - 1, is the next piece's boundary (so pieces
    # share it).
    n_pieces = config.max_map_pieces
    n = rg.num_points
    piece = jnp.cumsum(is_boundary) - 1
    start = (
        jnp.full((n_pieces,), n, jnp.int32)
        .at[jnp.where(is_boundary, piece, n_pieces)]
        .set(idx.astype(jnp.int32), mode="drop")
    )  # (S,) b_s; n = no piece
    src = start[:, None] + jnp.arange(num_p)[None]  # (S, P)
    src_c = jnp.minimum(src, n - 1)
    start_c = jnp.minimum(start, n - 1)
    out_valid = (
        (src < n) & valid[src_c] & (start_idx[src_c] == start_idx[start_c][:, None])
    )
    out_xy = jnp.where(out_valid[..., None], xy[src_c], 0.0).astype(jnp.float32)
    out_vec = jnp.where(out_valid[..., None], vec[src_c], 0.0).astype(jnp.float32)
    has_piece = start < n
    out_cls = jnp.where(has_piece, cls[start_c], -1).astype(jnp.int32)
    out_id = jnp.where(has_piece, rg.ids[start_c], -1).astype(jnp.int32)
    return MapPolylines(
        xy=out_xy, vec=out_vec, valid=out_valid, cls=out_cls, lane_id=out_id
    )
