"""Simulator datatypes: frozen pytree dataclasses with arbitrary leading batch dims.

Every container is a `flax.struct.dataclass` (immutable, a JAX pytree). Each array
field documents its shape; `...` stands for any number of leading batch dims, shared
by all fields of one container. Validity is always an explicit boolean mask
(True = valid); invalid entries hold the sentinel -1 (floats and ints) or False.

Time layout (WOMD): 91 steps at 10 Hz, current index 10, 80 future steps.
"""

from __future__ import annotations

import enum
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from waymax_lite import geometry

NUM_TIMESTEPS = 91
CURRENT_INDEX = 10
NUM_FUTURE_STEPS = 80
DT = 0.1
TIMESTEP_MICROS_INTERVAL = 100_000
SCENARIO_ID_LEN = 16


class ObjectType(enum.IntEnum):
    """WOMD object types (`state/type`)."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class MapElementIds(enum.IntEnum):
    """WOMD roadgraph sample types (`roadgraph_samples/type`)."""

    LANE_UNDEFINED = 0
    LANE_FREEWAY = 1
    LANE_SURFACE_STREET = 2
    LANE_BIKE_LANE = 3
    ROAD_LINE_UNKNOWN = 5
    ROAD_LINE_BROKEN_SINGLE_WHITE = 6
    ROAD_LINE_SOLID_SINGLE_WHITE = 7
    ROAD_LINE_SOLID_DOUBLE_WHITE = 8
    ROAD_LINE_BROKEN_SINGLE_YELLOW = 9
    ROAD_LINE_BROKEN_DOUBLE_YELLOW = 10
    ROAD_LINE_SOLID_SINGLE_YELLOW = 11
    ROAD_LINE_SOLID_DOUBLE_YELLOW = 12
    ROAD_LINE_PASSING_DOUBLE_YELLOW = 13
    ROAD_EDGE_UNKNOWN = 14
    ROAD_EDGE_BOUNDARY = 15
    ROAD_EDGE_MEDIAN = 16
    STOP_SIGN = 17
    CROSSWALK = 18
    SPEED_BUMP = 19
    DRIVEWAY = 20
    UNKNOWN = -1


LANE_TYPES = (0, 1, 2, 3)
ROAD_LINE_TYPES = tuple(range(5, 14))
# Offroad uses these two only; ROAD_EDGE_UNKNOWN (14) is deliberately excluded.
ROAD_EDGE_TYPES = (15, 16)


class TrafficLightStates(enum.IntEnum):
    """WOMD traffic-signal lane states."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


def _check_fields(obj: Any, float_fields, int_fields, bool_fields, suffix_ndim: int):
    """Checks dtypes and that every field has the same shape as the first one."""
    name = type(obj).__name__
    fields = float_fields + int_fields + bool_fields
    shapes = [tuple(getattr(obj, f).shape) for f in fields]
    # The most common shape is the reference, so the odd field out is named.
    ref_shape = max(set(shapes), key=shapes.count)
    for field, shape in zip(fields, shapes, strict=True):
        if shape != ref_shape:
            raise ValueError(f"{name}.{field} has shape {shape}, expected {ref_shape}")
    kinds = {"f": float_fields, "i": int_fields, "b": bool_fields}
    for kind, fields in kinds.items():
        for field in fields:
            dtype = getattr(obj, field).dtype
            ok = {
                "f": jnp.issubdtype(dtype, jnp.floating),
                "i": jnp.issubdtype(dtype, jnp.integer),
                "b": dtype == jnp.bool_,
            }[kind]
            if not ok:
                raise ValueError(f"{name}.{field} has dtype {dtype}, expected {kind}")
    if len(ref_shape) < suffix_ndim:
        raise ValueError(f"{name} needs at least {suffix_ndim} dims, got {ref_shape}")


@struct.dataclass
class Trajectory:
    """Object poses over time, global frame.

    Attributes (all `(..., num_objects, num_timesteps)`):
      x, y, z: position of the box centre [m].
      vel_x, vel_y: velocity [m/s].
      yaw: box heading, CCW from +x [rad] (-1 where invalid).
      valid: bool mask.
      timestamp_micros: int32 timestamps.
      length, width, height: box size [m], constant per object (-1 if never valid).

    Yaw convention: the readers (`waymax_lite.io`, both formats) wrap every
    logged yaw to [-pi, pi) as Waymax's loader does, `(yaw + pi) mod 2 pi - pi`
    computed in float32, so a loaded log is Waymax's to the bit. Simulated yaws
    are what the step that wrote them gives: the bicycle model wraps to
    [-pi, pi), IDM agents copy a logged (wrapped) yaw, `DeltaGlobal` /
    `DeltaLocal` add `dyaw` without wrapping (as in Waymax). Compare headings
    through `geometry.wrap_angle` of their difference, never directly.
    """

    x: jax.Array  # [..., A, T]
    y: jax.Array  # [..., A, T]
    z: jax.Array  # [..., A, T]
    vel_x: jax.Array  # [..., A, T]
    vel_y: jax.Array  # [..., A, T]
    yaw: jax.Array  # [..., A, T]
    valid: jax.Array  # [..., A, T] bool
    timestamp_micros: jax.Array  # [..., A, T] int32
    length: jax.Array  # [..., A, T]
    width: jax.Array  # [..., A, T]
    height: jax.Array  # [..., A, T]

    _FLOATS = ("x", "y", "z", "vel_x", "vel_y", "yaw", "length", "width", "height")

    @property
    def shape(self) -> tuple[int, ...]:
        """`(..., num_objects, num_timesteps)`."""
        return tuple(self.x.shape)

    @property
    def num_objects(self) -> int:
        return self.x.shape[-2]

    @property
    def num_timesteps(self) -> int:
        return self.x.shape[-1]

    @property
    def xy(self) -> jax.Array:
        """`(..., A, T, 2)`."""
        return jnp.stack([self.x, self.y], axis=-1)

    @property
    def xyz(self) -> jax.Array:
        """`(..., A, T, 3)`."""
        return jnp.stack([self.x, self.y, self.z], axis=-1)

    @property
    def vel_xy(self) -> jax.Array:
        """`(..., A, T, 2)`."""
        return jnp.stack([self.vel_x, self.vel_y], axis=-1)

    @property
    def speed(self) -> jax.Array:
        """`(..., A, T)`; -1 where invalid."""
        return jnp.where(self.valid, jnp.hypot(self.vel_x, self.vel_y), -1.0)

    @property
    def vel_yaw(self) -> jax.Array:
        """Velocity heading `(..., A, T)`; -1 where invalid."""
        return jnp.where(self.valid, jnp.arctan2(self.vel_y, self.vel_x), -1.0)

    @property
    def box5(self) -> jax.Array:
        """5-DoF boxes (x, y, length, width, yaw), `(..., A, T, 5)`."""
        return jnp.stack([self.x, self.y, self.length, self.width, self.yaw], axis=-1)

    @property
    def bbox_corners(self) -> jax.Array:
        """Corners FR, FL, RL, RR (CCW), `(..., A, T, 4, 2)`."""
        return geometry.box_corners(self.box5)

    def at(self, t: jax.Array | int) -> Trajectory:
        """Slices the time step `t` (scalar or `(...)`), keeping a time axis of 1."""
        t = jnp.asarray(t, jnp.int32)
        shape = self.x.shape

        def take(a):
            idx = jnp.broadcast_to(t.reshape(t.shape + (1, 1)), shape[:-1] + (1,))
            return jnp.take_along_axis(a, idx, axis=-1)

        return jax.tree.map(take, self)

    @classmethod
    def zeros(cls, shape: tuple[int, ...]) -> Trajectory:
        """All-invalid trajectory of `shape = (..., A, T)` filled with sentinels."""
        f = jnp.full(shape, -1.0, jnp.float32)
        return cls(
            x=f,
            y=f,
            z=f,
            vel_x=f,
            vel_y=f,
            yaw=f,
            valid=jnp.zeros(shape, bool),
            timestamp_micros=jnp.full(shape, -1, jnp.int32),
            length=f,
            width=f,
            height=f,
        )

    def validate(self) -> None:
        """Raises ValueError on inconsistent shapes or dtypes."""
        _check_fields(
            self,
            self._FLOATS,
            ("timestamp_micros",),
            ("valid",),
            suffix_ndim=2,
        )


@struct.dataclass
class ObjectMetadata:
    """Per-object static information.

    Attributes (all `(..., num_objects)`):
      ids: int32 track id (-1 for padding).
      object_types: int32 `ObjectType`.
      is_sdc: the self-driving car (exactly one True per scenario).
      is_modeled: `tracks_to_predict`.
      is_valid: a real track occupies this slot.
      objects_of_interest: WOMD objects of interest.
      is_controlled: controlled by a policy in the simulator.
    """

    ids: jax.Array  # [..., A] int32
    object_types: jax.Array  # [..., A] int32
    is_sdc: jax.Array  # [..., A] bool
    is_modeled: jax.Array  # [..., A] bool
    is_valid: jax.Array  # [..., A] bool
    objects_of_interest: jax.Array  # [..., A] bool
    is_controlled: jax.Array  # [..., A] bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.ids.shape)

    @property
    def num_objects(self) -> int:
        return self.ids.shape[-1]

    @property
    def sdc_index(self) -> jax.Array:
        """Index of the SDC, `(...)` int32."""
        return jnp.argmax(self.is_sdc, axis=-1).astype(jnp.int32)

    def validate(self) -> None:
        _check_fields(
            self,
            (),
            ("ids", "object_types"),
            (
                "is_sdc",
                "is_modeled",
                "is_valid",
                "objects_of_interest",
                "is_controlled",
            ),
            suffix_ndim=1,
        )


@struct.dataclass
class RoadgraphPoints:
    """Roadgraph samples (about 1 m apart along each polyline).

    Attributes (all `(..., num_points)`):
      x, y, z: sample position [m].
      dir_x, dir_y, dir_z: unit vector to the next sample of the same polyline;
        (0, 0, 0) at the last sample of each polyline.
      types: int32 `MapElementIds`.
      ids: int32 map feature id.
      valid: bool mask.
    """

    x: jax.Array  # [..., R]
    y: jax.Array  # [..., R]
    z: jax.Array  # [..., R]
    dir_x: jax.Array  # [..., R]
    dir_y: jax.Array  # [..., R]
    dir_z: jax.Array  # [..., R]
    types: jax.Array  # [..., R] int32
    ids: jax.Array  # [..., R] int32
    valid: jax.Array  # [..., R] bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.x.shape)

    @property
    def num_points(self) -> int:
        return self.x.shape[-1]

    @property
    def xy(self) -> jax.Array:
        """`(..., R, 2)`."""
        return jnp.stack([self.x, self.y], axis=-1)

    @property
    def xyz(self) -> jax.Array:
        """`(..., R, 3)`."""
        return jnp.stack([self.x, self.y, self.z], axis=-1)

    @property
    def dir_xy(self) -> jax.Array:
        """`(..., R, 2)`."""
        return jnp.stack([self.dir_x, self.dir_y], axis=-1)

    @classmethod
    def empty(cls, num_points: int) -> RoadgraphPoints:
        f = jnp.full((num_points,), -1.0, jnp.float32)
        i = jnp.full((num_points,), -1, jnp.int32)
        return cls(f, f, f, f, f, f, i, i, jnp.zeros((num_points,), bool))

    def validate(self) -> None:
        _check_fields(
            self,
            ("x", "y", "z", "dir_x", "dir_y", "dir_z"),
            ("types", "ids"),
            ("valid",),
            suffix_ndim=1,
        )


@struct.dataclass
class TrafficLights:
    """Traffic-signal lane states over time.

    Attributes (all `(..., num_traffic_lights, num_timesteps)`):
      x, y, z: stop point [m].
      state: int32 `TrafficLightStates`.
      lane_ids: int32 id of the controlled lane (roadgraph `ids`).
      valid: bool mask.
    """

    x: jax.Array  # [..., L, T]
    y: jax.Array  # [..., L, T]
    z: jax.Array  # [..., L, T]
    state: jax.Array  # [..., L, T] int32
    lane_ids: jax.Array  # [..., L, T] int32
    valid: jax.Array  # [..., L, T] bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.x.shape)

    @property
    def num_traffic_lights(self) -> int:
        return self.x.shape[-2]

    @property
    def xy(self) -> jax.Array:
        """`(..., L, T, 2)`."""
        return jnp.stack([self.x, self.y], axis=-1)

    @classmethod
    def empty(cls, num_lights: int, num_timesteps: int = NUM_TIMESTEPS):
        shape = (num_lights, num_timesteps)
        f = jnp.full(shape, -1.0, jnp.float32)
        i = jnp.full(shape, -1, jnp.int32)
        return cls(f, f, f, i, i, jnp.zeros(shape, bool))

    def validate(self) -> None:
        _check_fields(
            self, ("x", "y", "z"), ("state", "lane_ids"), ("valid",), suffix_ndim=2
        )


@struct.dataclass
class Paths:
    """Candidate routes of the SDC (`sdc_paths`, WOMD v1.3.1) or reference lines.

    Attributes:
      x, y, z: `(..., P, Q)` path samples [m].
      ids: `(..., P, Q)` int32 lane id of each sample.
      valid: `(..., P, Q)` bool.
      arc_length: `(..., P, Q)` distance from the path start [m].
      on_route: `(..., P, 1)` bool, the path follows the SDC's route.
    """

    x: jax.Array  # [..., P, Q]
    y: jax.Array  # [..., P, Q]
    z: jax.Array  # [..., P, Q]
    ids: jax.Array  # [..., P, Q] int32
    valid: jax.Array  # [..., P, Q] bool
    arc_length: jax.Array  # [..., P, Q]
    on_route: jax.Array  # [..., P, 1] bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.x.shape)

    @property
    def num_paths(self) -> int:
        return self.x.shape[-2]

    @property
    def xy(self) -> jax.Array:
        """`(..., P, Q, 2)`."""
        return jnp.stack([self.x, self.y], axis=-1)

    @classmethod
    def empty(cls, num_paths: int, num_points: int) -> Paths:
        shape = (num_paths, num_points)
        f = jnp.full(shape, -1.0, jnp.float32)
        return cls(
            x=f,
            y=f,
            z=f,
            ids=jnp.full(shape, -1, jnp.int32),
            valid=jnp.zeros(shape, bool),
            arc_length=f,
            on_route=jnp.zeros((num_paths, 1), bool),
        )

    def validate(self) -> None:
        _check_fields(
            self, ("x", "y", "z", "arc_length"), ("ids",), ("valid",), suffix_ndim=2
        )
        want = self.x.shape[:-1] + (1,)
        if self.on_route.shape != want:
            raise ValueError(
                f"Paths.on_route has shape {self.on_route.shape}, expected {want}"
            )


@struct.dataclass
class SimulatorState:
    """The full state of one (or a batch of) scenario(s).

    Attributes:
      sim_trajectory: `(..., A, T)` simulated poses; entries after `timestep` are
        meaningless.
      log_trajectory: `(..., A, T)` logged poses.
      log_traffic_light: `(..., L, T)` logged traffic lights.
      object_metadata: `(..., A)`.
      roadgraph_points: `(..., R)`.
      sdc_paths: `(..., P, Q)`; all invalid when the data has none.
      timestep: `(...)` int32 current time index.
      scenario_id: `(..., 16)` uint8 ASCII of the scenario id (zero padded).
    """

    sim_trajectory: Trajectory
    log_trajectory: Trajectory
    log_traffic_light: TrafficLights
    object_metadata: ObjectMetadata
    roadgraph_points: RoadgraphPoints
    sdc_paths: Paths
    timestep: jax.Array  # [...] int32
    scenario_id: jax.Array  # [..., 16] uint8

    @property
    def shape(self) -> tuple[int, ...]:
        """The batch dims `(...)`."""
        return tuple(self.timestep.shape)

    @property
    def batch_dims(self) -> tuple[int, ...]:
        return self.shape

    @property
    def num_objects(self) -> int:
        return self.log_trajectory.num_objects

    @property
    def current_sim_trajectory(self) -> Trajectory:
        """`(..., A, 1)`."""
        return self.sim_trajectory.at(self.timestep)

    @property
    def current_log_trajectory(self) -> Trajectory:
        """`(..., A, 1)`."""
        return self.log_trajectory.at(self.timestep)

    @property
    def remaining_timesteps(self) -> jax.Array:
        return self.log_trajectory.num_timesteps - 1 - self.timestep

    @property
    def is_done(self) -> jax.Array:
        return self.timestep + 1 >= self.log_trajectory.num_timesteps

    def validate(self) -> None:
        """Raises ValueError on inconsistent shapes or dtypes across all fields."""
        for part in (
            self.sim_trajectory,
            self.log_trajectory,
            self.log_traffic_light,
            self.object_metadata,
            self.roadgraph_points,
            self.sdc_paths,
        ):
            part.validate()
        batch = self.shape
        nb = len(batch)
        if self.sim_trajectory.shape != self.log_trajectory.shape:
            raise ValueError(
                f"sim_trajectory {self.sim_trajectory.shape} != "
                f"log_trajectory {self.log_trajectory.shape}"
            )
        parts = {
            "log_trajectory": self.log_trajectory.shape,
            "log_traffic_light": self.log_traffic_light.shape,
            "object_metadata": self.object_metadata.shape,
            "roadgraph_points": self.roadgraph_points.shape,
            "sdc_paths": self.sdc_paths.shape,
            "scenario_id": tuple(self.scenario_id.shape),
        }
        for name, shape in parts.items():
            if tuple(shape[:nb]) != batch:
                raise ValueError(f"{name} batch dims {shape[:nb]} != timestep {batch}")
        if self.object_metadata.shape[nb:] != (self.log_trajectory.shape[nb],):
            raise ValueError(
                f"object_metadata {self.object_metadata.shape} does not match "
                f"log_trajectory {self.log_trajectory.shape}"
            )
        if self.log_traffic_light.shape[-1] != self.log_trajectory.shape[-1]:
            raise ValueError(
                "traffic lights and trajectory have different time lengths"
            )
        if tuple(self.scenario_id.shape[nb:]) != (SCENARIO_ID_LEN,):
            raise ValueError(f"scenario_id shape {self.scenario_id.shape}")
        if not jnp.issubdtype(self.timestep.dtype, jnp.integer):
            raise ValueError(f"timestep dtype {self.timestep.dtype}")


@struct.dataclass
class Action:
    """A generic action: `data (..., A, D)`, `valid (..., A, 1)`."""

    data: jax.Array  # [..., A, D]
    valid: jax.Array  # [..., A, 1] bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.data.shape[:-1])

    def validate(self) -> None:
        if self.valid.shape != self.data.shape[:-1] + (1,):
            raise ValueError(
                f"Action.valid {self.valid.shape} vs data {self.data.shape}"
            )


@struct.dataclass
class TrajectoryUpdate:
    """The next pose of every object; each field `(..., A, 1)`."""

    x: jax.Array
    y: jax.Array
    yaw: jax.Array
    vel_x: jax.Array
    vel_y: jax.Array
    valid: jax.Array  # bool

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.x.shape)

    def as_action(self) -> Action:
        """5-D state action (x, y, yaw, vel_x, vel_y) for `StateDynamics`."""
        data = jnp.concatenate([self.x, self.y, self.yaw, self.vel_x, self.vel_y], -1)
        return Action(data=data, valid=self.valid)

    def validate(self) -> None:
        _check_fields(
            self, ("x", "y", "yaw", "vel_x", "vel_y"), (), ("valid",), suffix_ndim=1
        )


def encode_scenario_id(scenario_id: str) -> np.ndarray:
    """ASCII-encodes a scenario id into a `(16,)` uint8 array (zero padded)."""
    raw = scenario_id.encode("ascii")
    if len(raw) > SCENARIO_ID_LEN:
        raise ValueError(
            f"scenario id {scenario_id!r} is longer than {SCENARIO_ID_LEN} chars"
        )
    out = np.zeros((SCENARIO_ID_LEN,), np.uint8)
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def decode_scenario_id(encoded: Any) -> str:
    """Inverse of `encode_scenario_id` for one scenario."""
    raw = bytes(np.asarray(encoded, np.uint8).tolist())
    return raw.rstrip(b"\x00").decode("ascii")


def stack_states(states: list[SimulatorState]) -> SimulatorState:
    """Stacks states of equal capacities along a new leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def unstack_state(state: SimulatorState, index: int) -> SimulatorState:
    """Returns scenario `index` of a state with one leading batch dim."""
    return jax.tree.map(lambda x: x[index], state)


def fill_invalid_trajectory(traj: Trajectory) -> Trajectory:
    """Sets every field of invalid entries to its sentinel."""
    valid = traj.valid

    def fill(name, value):
        if name == "valid":
            return value
        return jnp.where(valid, value, jnp.asarray(-1, value.dtype))

    return Trajectory(**{k: fill(k, getattr(traj, k)) for k in _TRAJ_FIELDS})


_TRAJ_FIELDS = (
    "x",
    "y",
    "z",
    "vel_x",
    "vel_y",
    "yaw",
    "valid",
    "timestamp_micros",
    "length",
    "width",
    "height",
)


def assert_batch_dims(state: SimulatorState, batch_dims: tuple[int, ...]) -> None:
    """Raises if `state` does not have exactly `batch_dims` leading dims."""
    chex.assert_shape(state.timestep, batch_dims)


def make_simulator_state(
    log_trajectory: Trajectory,
    object_metadata: ObjectMetadata,
    roadgraph_points: RoadgraphPoints,
    log_traffic_light: TrafficLights,
    sdc_paths: Paths | None = None,
    scenario_id: str | np.ndarray = "",
    timestep: int = CURRENT_INDEX,
) -> SimulatorState:
    """Builds an unbatched state at `timestep` with the log copied into the sim.

    `sim_trajectory[..., :timestep + 1]` equals the log; later steps hold sentinels.
    A missing `sdc_paths` becomes one all-invalid path of one point.
    """
    num_t = log_trajectory.num_timesteps
    keep = jnp.arange(num_t) <= timestep

    def copy(log_field, name):
        if name == "valid":
            return log_field & keep
        return jnp.where(keep, log_field, jnp.asarray(-1, log_field.dtype))

    sim = Trajectory(**{k: copy(getattr(log_trajectory, k), k) for k in _TRAJ_FIELDS})
    if sdc_paths is None:
        sdc_paths = Paths.empty(1, 1)
    if isinstance(scenario_id, str):
        scenario_id = encode_scenario_id(scenario_id)
    return SimulatorState(
        sim_trajectory=sim,
        log_trajectory=log_trajectory,
        log_traffic_light=log_traffic_light,
        object_metadata=object_metadata,
        roadgraph_points=roadgraph_points,
        sdc_paths=sdc_paths,
        timestep=jnp.asarray(timestep, jnp.int32),
        scenario_id=jnp.asarray(scenario_id, jnp.uint8),
    )
