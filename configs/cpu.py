"""A model that trains to a useful policy on a 2-core CPU (version 2 of `cpu`).

The sizes of `cpu_v1` with cheaper point encoders: the PointNets over map-piece
and reference-line points are 32 -> 64 -> D wide instead of PLUTO's
128 -> 256 -> D (they encode 64 x 20 map points per sample and dominated the
train step's FLOPs), and pool padded points by filling them with a valid one
instead of masking every activation; the clip + AdamW run on the raveled
parameters (`optim.flat`: the same update, a shorter compile).

Same architecture as `paper` (DPE + CMD with a scene-aware router), narrower and
shallower, with fewer tokens: D = 64, 2 encoder + 3 decoder layers, 8 routed
experts top-2 plus 1 shared, 16 agents, 64 map pieces of 20 points (they reach
about 80 m along the route, the length of an 8 s plan), 3 reference lines.
"""

import dataclasses

from carplan_jax.config import schema as _config
from configs import cpu_v1


def get_config() -> _config.ExperimentConfig:
    v1 = cpu_v1.get_config()
    return dataclasses.replace(
        v1,
        name="cpu",
        model=dataclasses.replace(v1.model, points_hidden=32, points_fill_padding=True),
        optim=dataclasses.replace(v1.optim, flat=True),
    )
