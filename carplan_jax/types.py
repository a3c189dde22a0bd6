"""Pytrees exchanged by the features, the model, the losses and the policy.

All are frozen `flax.struct` dataclasses. Shapes are given for one sample; any
number of leading batch dims `...` may precede them (shared by all fields).
Sizes: N_a agents, H history frames, M map pieces, P points per piece, R reference
lines, Q points per line, T future steps, K longitudinal modes, E routed experts,
L MoE layers. Frames: everything is in the AV frame at the current step (origin =
AV box centre, +x = AV heading).
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

Params = Any
PRNGKey = jax.Array

# Agent categories (embedding indices).
AGENT_AV, AGENT_VEHICLE, AGENT_PEDESTRIAN, AGENT_CYCLIST, AGENT_OTHER = range(5)
NUM_AGENT_TYPES = 5
# Map piece classes (embedding indices) from WOMD roadgraph types.
MAP_LANE, MAP_ROAD_LINE, MAP_ROAD_EDGE, MAP_STOP_SIGN = 0, 1, 2, 3
MAP_CROSSWALK, MAP_SPEED_BUMP, MAP_DRIVEWAY = 4, 5, 6
NUM_MAP_TYPES = 7
# Traffic-light classes of a lane piece at the current step.
TL_NONE, TL_UNKNOWN, TL_GO, TL_CAUTION, TL_STOP = range(5)
NUM_TL_STATES = 5
# AV state tokens.
AV_STATE_NAMES = ("x", "y", "yaw", "speed", "accel", "yaw_rate")


@struct.dataclass
class Features:
    """Model inputs for one AV at one step.

    Attributes:
      av_state: `(6,)` [x, y, yaw (all 0 in the AV frame), speed [m/s],
        longitudinal acceleration [m/s^2], yaw rate [rad/s]].
      agent_pos: `(N_a, H, 2)` neighbour box centres; frame H-1 is the current.
      agent_heading: `(N_a, H)` [rad].
      agent_vel: `(N_a, H, 2)` velocity vectors [m/s].
      agent_size: `(N_a, H, 2)` (length, width) [m].
      agent_valid: `(N_a, H)` bool.
      agent_type: `(N_a,)` int32 `AGENT_*`.
      agent_index: `(N_a,)` int32 object index in the state (-1 = padding).
      map_pos: `(M, P, 2)` polyline-piece points.
      map_vec: `(M, P, 2)` vector to the next point of the polyline (0 at ends).
      map_valid: `(M, P)` bool.
      map_type: `(M,)` int32 `MAP_*`.
      map_center: `(M, 3)` (x, y, heading) of the piece's middle point.
      map_tl: `(M,)` int32 `TL_*` traffic-light state of lane pieces.
      map_on_route: `(M,)` bool, lane pieces along an on-route reference line.
      ref_pos: `(R, Q, 2)` reference-line points starting at the AV's projection.
      ref_vec: `(R, Q, 2)` segment vectors.
      ref_valid: `(R, Q)` bool.
      ref_on_route: `(R,)` bool.
    """

    av_state: jax.Array  # [..., 6]
    agent_pos: jax.Array  # [..., N_a, H, 2]
    agent_heading: jax.Array  # [..., N_a, H]
    agent_vel: jax.Array  # [..., N_a, H, 2]
    agent_size: jax.Array  # [..., N_a, H, 2]
    agent_valid: jax.Array  # [..., N_a, H] bool
    agent_type: jax.Array  # [..., N_a] int32
    agent_index: jax.Array  # [..., N_a] int32
    map_pos: jax.Array  # [..., M, P, 2]
    map_vec: jax.Array  # [..., M, P, 2]
    map_valid: jax.Array  # [..., M, P] bool
    map_type: jax.Array  # [..., M] int32
    map_center: jax.Array  # [..., M, 3]
    map_tl: jax.Array  # [..., M] int32
    map_on_route: jax.Array  # [..., M] bool
    ref_pos: jax.Array  # [..., R, Q, 2]
    ref_vec: jax.Array  # [..., R, Q, 2]
    ref_valid: jax.Array  # [..., R, Q] bool
    ref_on_route: jax.Array  # [..., R] bool

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.av_state.shape[:-1])

    @property
    def agent_mask(self) -> jax.Array:
        """`(..., N_a)` agents with at least one valid history frame."""
        return self.agent_valid.any(-1)

    @property
    def map_mask(self) -> jax.Array:
        """`(..., M)` pieces with at least one valid point."""
        return self.map_valid.any(-1)

    @property
    def ref_mask(self) -> jax.Array:
        """`(..., R)` reference lines with at least one valid point."""
        return self.ref_valid.any(-1)


@struct.dataclass
class Targets:
    """Training targets (from the logged future), AV frame at the current step.

    Attributes:
      av_future: `(T, 5)` (x, y, yaw, vel_x, vel_y) of the AV at t+1..t+T.
      av_future_valid: `(T,)` bool.
      agent_future: `(N_a, T, 5)` the same for the selected agents.
      agent_future_valid: `(N_a, T)` bool.
      disp_agent: `(N_a, T, 2)` DPE target: agent position - AV position.
      disp_agent_valid: `(N_a, T)` bool (agent and AV valid).
      disp_map: `(M, T, 2)` DPE target: piece centre - AV position.
      disp_map_valid: `(M, T)` bool (piece and AV valid).
      ref_projection: `(R, 2)` (s, d): arc length along the line and unsigned
        distance to it of the last valid AV future point (PLUTO's target rule).
      edge_xy: `(E, 2)` road-edge samples nearest the logged AV path.
      edge_dir: `(E, 2)` their unit directions (drivable side on the left).
      edge_dir_prev: `(E, 2)` the previous sample's direction on the same
        polyline (0 if none), for the offroad side rule at corners.
      edge_valid: `(E,)` bool.
    """

    av_future: jax.Array  # [..., T, 5]
    av_future_valid: jax.Array  # [..., T] bool
    agent_future: jax.Array  # [..., N_a, T, 5]
    agent_future_valid: jax.Array  # [..., N_a, T] bool
    disp_agent: jax.Array  # [..., N_a, T, 2]
    disp_agent_valid: jax.Array  # [..., N_a, T] bool
    disp_map: jax.Array  # [..., M, T, 2]
    disp_map_valid: jax.Array  # [..., M, T] bool
    ref_projection: jax.Array  # [..., R, 2]
    edge_xy: jax.Array  # [..., E, 2]
    edge_dir: jax.Array  # [..., E, 2]
    edge_dir_prev: jax.Array  # [..., E, 2]
    edge_valid: jax.Array  # [..., E] bool


@struct.dataclass
class Batch:
    """A training batch: `features` and `targets` with a leading `(B,)`."""

    features: Features
    targets: Targets


@struct.dataclass
class PlannerOutput:
    """What `policy.plan` returns: candidate plans, scores, routing statistics.

    Attributes:
      trajectories: `(R, K, T, 5)` (x, y, yaw, vel_x, vel_y) candidates.
      logits: `(R, K)` candidate scores; invalid candidates hold -1e9.
      mode_valid: `(R, K)` bool, the candidate's reference line is valid.
      ref_free: `(T, 5)` the fallback (reference-free) trajectory.
      has_reference: `()` bool, at least one valid reference line.
      router_probs: `(L, R, K, E)` softmax router scores of each MoE layer.
      router_selected: `(L, R, K, E)` bool, the top-K experts of each query.
    """

    trajectories: jax.Array  # [..., R, K, T, 5]
    logits: jax.Array  # [..., R, K]
    mode_valid: jax.Array  # [..., R, K] bool
    ref_free: jax.Array  # [..., T, 5]
    has_reference: jax.Array  # [...] bool
    router_probs: jax.Array  # [..., L, R, K, E]
    router_selected: jax.Array  # [..., L, R, K, E] bool


@struct.dataclass
class TrainExtras:
    """Training-only intermediate results of the policy network.

    Attributes:
      scene: `(1 + N_a + M, D)` encoder output S' (= F^D): [AV; agents; map].
      scene_mask: `(1 + N_a + M,)` bool.
      traj_raw: `(R, K, T, 6)` (x, y, cos, sin, vel_x, vel_y) candidates.
      ref_free_raw: `(T, 6)` the same for the fallback trajectory.
      router_logits: `(L, R, K, E)` gate logits of each MoE layer (z-loss).
    """

    scene: jax.Array
    scene_mask: jax.Array
    traj_raw: jax.Array
    ref_free_raw: jax.Array
    router_logits: jax.Array
