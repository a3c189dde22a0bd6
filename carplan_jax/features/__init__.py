"""The policy's inputs: features and targets from a `SimulatorState`, reference lines.

  lines = build_reference_lines(state, config.features)   # host, once per scenario
  item = build_batch_item(state, lines, config.features)  # jittable: features + targets
  feats = build_features(state, lines, config.features)   # jittable, any step t

`reference_lines` (numpy, host side) builds the lane-graph routes the decoder
queries; `build` (jittable) builds everything else at the state's current step.
"""

from carplan_jax.features import reference_lines
from carplan_jax.features.build import (
    MapPolylines,
    build_batch_item,
    build_features,
    build_targets,
    dummy_features,
    dummy_targets,
    prepare_map_polylines,
    ref_projection,
)
from carplan_jax.features.reference_lines import build_reference_lines

__all__ = [
    "MapPolylines",
    "build_batch_item",
    "build_features",
    "build_reference_lines",
    "build_targets",
    "dummy_features",
    "dummy_targets",
    "prepare_map_polylines",
    "ref_projection",
    "reference_lines",
]
