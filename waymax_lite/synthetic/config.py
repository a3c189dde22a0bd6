"""The options of scenario generation: `SyntheticConfig`."""

from __future__ import annotations

import dataclasses

from waymax_lite.synthetic.layouts import LAYOUTS

__all__ = ["DEFAULT_LAYOUT_WEIGHTS", "SyntheticConfig"]

DEFAULT_LAYOUT_WEIGHTS = (
    ("straight", 0.12),
    ("curve", 0.10),
    ("s_bend", 0.08),
    ("merge", 0.08),
    ("four_way", 0.27),
    ("t_junction", 0.18),
    ("roundabout", 0.17),
)


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Capacities and options of generated scenarios.

    Attributes:
      max_num_objects: object slots A.
      max_num_rg_points: roadgraph capacity R.
      num_traffic_lights: light slots L.
      include_sdc_paths: record candidate routes as `sdc_paths` (else all invalid).
      num_paths, points_per_path: `sdc_paths` capacity P x Q (1 m spacing).
      observation_noise: std [m] of Gaussian noise on logged x/y of non-SDC
        objects (yaw noise = noise / 5 rad); 0 = clean logs.
      layouts: `(name, weight)` pairs of the layouts to sample.
      warmup_steps: simulated 10 Hz steps before the first logged step.
      sensor_range: objects farther than this from the SDC are invalid [m].
      max_attempts: re-draws (with attempt-indexed seeds) of a scene whose SDC
        would overlap, go off-road or leave the map.
    """

    max_num_objects: int = 32
    max_num_rg_points: int = 4000
    num_traffic_lights: int = 16
    include_sdc_paths: bool = True
    num_paths: int = 8
    points_per_path: int = 200
    observation_noise: float = 0.0
    layouts: tuple = DEFAULT_LAYOUT_WEIGHTS
    warmup_steps: int = 40
    sensor_range: float = 80.0
    max_attempts: int = 4

    def __post_init__(self):
        for name in (
            "max_num_objects",
            "max_num_rg_points",
            "num_traffic_lights",
            "num_paths",
            "points_per_path",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(
                    f"SyntheticConfig.{name} must be a positive int, got {v!r}"
                )
        names = [n for n, _ in self.layouts]
        bad = [n for n in names if n not in LAYOUTS]
        if bad or not names:
            raise ValueError(f"unknown layouts {bad}; expected some of {LAYOUTS}")
