"""Frozen configuration dataclasses and presets for loading scenarios."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Fixed capacities every loaded `SimulatorState` is padded or cut to.

    Attributes:
      max_num_objects: object slots A. Scenes with more tracks keep the SDC, then
        tracks to predict and objects of interest, then the nearest to the SDC.
      max_num_rg_points: roadgraph samples R (WOMD v1.1: 20,000; v1.2+: 30,000).
      num_traffic_lights: traffic-light slots L.
      num_paths: `sdc_paths` slots P (WOMD v1.3.1: 45).
      num_points_per_path: samples per path Q (WOMD v1.3.1: 800).
      include_sdc_paths: read `path_samples/*` when present.
      check_crc: verify TFRecord CRC32C checksums.
    """

    max_num_objects: int = 128
    max_num_rg_points: int = 20_000
    num_traffic_lights: int = 16
    num_paths: int = 45
    num_points_per_path: int = 800
    include_sdc_paths: bool = True
    check_crc: bool = True

    def __post_init__(self):
        for name in (
            "max_num_objects",
            "max_num_rg_points",
            "num_traffic_lights",
            "num_paths",
            "num_points_per_path",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"DatasetConfig.{name} must be a positive int, got {value!r}"
                )


WOMD_1_1 = DatasetConfig(
    max_num_rg_points=20_000,
    num_paths=1,
    num_points_per_path=1,
    include_sdc_paths=False,
)
WOMD_1_3_1 = DatasetConfig(
    max_num_rg_points=30_000, num_paths=45, num_points_per_path=800
)
