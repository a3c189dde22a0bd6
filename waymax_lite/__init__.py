"""waymax_lite: a pure-JAX closed-loop driving simulator in the style of Waymax.

Modules (import them, not names): `datatypes` (the state pytrees), `geometry`,
`config` (dataset capacities), `io` (WOMD readers without TensorFlow, shards),
`dynamics`, `simulator` (reset/step), `agents` (sim agents and SDC actors),
`metrics`, `evaluation` (LatentDriver episode aggregation), `nuplan` (nuPlan's
closed-loop score), `compare` (paired differences of two evaluations),
`rollout` (the scan),
`runner` (batched evaluation), `results` (the results files of both eval
commands), `controller` (plan tracking), `viz` (pictures),
`synthetic` (the embedded procedural dataset, imported on demand).
"""

from waymax_lite import (
    agents,
    compare,
    config,
    controller,
    datatypes,
    dynamics,
    evaluation,
    geometry,
    io,
    metrics,
    results,
    rollout,
    runner,
    simulator,
    viz,
)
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
    "agents",
    "compare",
    "config",
    "controller",
    "datatypes",
    "dynamics",
    "evaluation",
    "geometry",
    "io",
    "metrics",
    "nuplan",
    "results",
    "rollout",
    "runner",
    "simulator",
    "viz",
]
