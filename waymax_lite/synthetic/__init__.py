"""Synthetic WOMD-layout driving scenarios: the embedded default dataset.

`generate_scenario(split, index, config)` returns scenario `index` of a named
split (`synthetic-train` unbounded, `synthetic-val` / `synthetic-test` 1,000
held-out scenes each; `synthetic-dev` 1,000 scenes for closed-loop checkpoint
selection) as a `SimulatorState` with 91 steps at 10 Hz, current
index 10, an expert SDC, traffic, pedestrians, cyclists, parked cars, traffic
lights and a roadgraph with WOMD type ids. Each scenario is a pure function of
(split seed, index). `generate_windows(split, index, config, num_windows,
stride)` cuts several training windows from one longer episode;
`generate_windows_batch` does so for many episodes simulated together (faster,
same arrays).
"""

from waymax_lite.synthetic.roads import LAYOUTS, RoadNetwork, build_network
from waymax_lite.synthetic.scenario import (
    GenerationError,
    ScenarioInfo,
    SyntheticConfig,
    generate_batch,
    generate_flat,
    generate_scenario,
    generate_windows,
    generate_windows_batch,
    stack_flat,
    state_from_flat,
)
from waymax_lite.synthetic.splits import SPLITS, get_split, scenario_id
from waymax_lite.synthetic.stream import iterate_batches

__all__ = [
    "LAYOUTS",
    "SPLITS",
    "GenerationError",
    "RoadNetwork",
    "ScenarioInfo",
    "SyntheticConfig",
    "build_network",
    "generate_batch",
    "generate_flat",
    "generate_scenario",
    "generate_windows",
    "generate_windows_batch",
    "get_split",
    "iterate_batches",
    "scenario_id",
    "stack_flat",
    "state_from_flat",
]
