"""waymax_lite: a pure-JAX closed-loop driving simulator in the style of Waymax.

Public API (grows as modules land): datatypes, geometry, config.
"""

from waymax_lite import config, datatypes, geometry
from waymax_lite.config import DatasetConfig
from waymax_lite.datatypes import (
    Action,
    ObjectMetadata,
    Paths,
    RoadgraphPoints,
    SimulatorState,
    TrafficLights,
    Trajectory,
    TrajectoryUpdate,
)

__all__ = [
    "Action",
    "DatasetConfig",
    "ObjectMetadata",
    "Paths",
    "RoadgraphPoints",
    "SimulatorState",
    "TrafficLights",
    "Trajectory",
    "TrajectoryUpdate",
    "config",
    "datatypes",
    "geometry",
]
