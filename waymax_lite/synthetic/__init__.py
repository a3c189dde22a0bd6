"""Synthetic WOMD-layout driving scenarios: the embedded default dataset.

`generate_scenario(split, index, config)` returns scenario `index` of a named
split (`synthetic-train` unbounded, `synthetic-val` / `synthetic-test` 1,000
held-out scenes each; `synthetic-dev` 1,000 scenes for closed-loop checkpoint
selection) as a `SimulatorState` with 91 steps at 10 Hz, current
index 10, an expert SDC, traffic, pedestrians, cyclists, parked cars, traffic
lights and a roadgraph with WOMD type ids. Each scenario is a pure function of
(split seed, index). `generate_windows(split, index, config, num_windows,
stride)` cuts several training windows from one longer episode;
`generate_windows_batch` does so for many episodes simulated together (the
same arrays, sharing the array work of each step).

Modules, in the order a scene is made:

* `polylines`: 2-D polyline geometry (resampling, arc length, headings,
  curvature, offsets, connector curves);
* `network`: the road-network data model (`Lane`, `PedPath`, `RoadNetwork`,
  `NetworkBuilder`) and the WOMD roadgraph type ids;
* `corridor`: the corridor building block (reference line, lanes, kerbs,
  crosswalks);
* `layouts`: `LAYOUTS`, `build_network` and the corridor layouts;
  `junctions`: the four-way, T-junction and roundabout layouts;
* `splits`: the named splits and their seeds;
* `config`: `SyntheticConfig`;
* `population`: placing the SDC and the other agents; `expert`: the SDC's
  start, routes and `sdc_paths`;
* `traffic`: the traffic simulation; `simulate`: whole episodes;
* `log_checks`: overlap and off-road checks of an episode's log;
  `roadgraph`: a network as roadgraph samples;
* `windows`: cutting and checking an episode's 91-step windows;
  `assemble`: one window as flat arrays and a `SimulatorState`;
* `scenario`: the entry points (`generate_*`); `stream`, `report`: batches
  for training, data checks and shards.
"""

from waymax_lite.synthetic.assemble import ScenarioInfo, stack_flat, state_from_flat
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.layouts import LAYOUTS, build_network
from waymax_lite.synthetic.network import RoadNetwork
from waymax_lite.synthetic.scenario import (
    GenerationError,
    generate_batch,
    generate_flat,
    generate_scenario,
    generate_windows,
    generate_windows_batch,
)
from waymax_lite.synthetic.simulate import scenario_layout
from waymax_lite.synthetic.splits import (
    SPLITS,
    get_split,
    parse_scenario_id,
    scenario_id,
)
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
    "parse_scenario_id",
    "scenario_id",
    "scenario_layout",
    "stack_flat",
    "state_from_flat",
]
