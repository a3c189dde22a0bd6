"""The policy's inputs: features and targets from a `SimulatorState`, reference lines.

  lines = build_reference_lines(state, config.features)   # host, once per scenario
  feats = build_features(state, lines, config.features)   # jittable, any step t
  item = build_batch_item(state, lines, config.features)  # jittable: features + targets

Modules: `reference_lines` (numpy, host side: the lane-graph routes the decoder
queries), `map_pieces` (the roadgraph cut into polyline pieces, once per
scenario), `build` (the features at the state's step), `targets` (the training
targets from the logged future), `distances` (exact squared distances, computed
the fast way).
"""

from carplan_jax.features import reference_lines
from carplan_jax.features.build import build_features, dummy_features
from carplan_jax.features.map_pieces import MapPolylines, prepare_map_polylines
from carplan_jax.features.reference_lines import build_reference_lines
from carplan_jax.features.targets import (
    build_batch_item,
    build_targets,
    dummy_targets,
    ref_projection,
)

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
