"""Studies over many runs: the ablation (`ablate`), its tables (`tables`) and
pictures (`plots`), a trained run's evaluation in the studies' agents modes
(`cell_eval`), any trained runs side by side (`compare_runs`, `carplan
compare-runs`), what its components do in the trained models (`diagnose`,
numbers from `probes`; also `python -m carplan_jax.studies.diagnose`), and the
closed-loop dev learning curves of any runs (`curves`, also
`python -m carplan_jax.studies.curves`). Submodules load on first use."""

import importlib

__all__ = [
    "ablate",
    "adopt",
    "cell_eval",
    "compare_runs",
    "curves",
    "diagnose",
    "plots",
    "probes",
    "tables",
]


def __getattr__(name):
    if name in __all__:
        return importlib.import_module(f"carplan_jax.studies.{name}")
    raise AttributeError(f"module 'carplan_jax.studies' has no attribute {name!r}")
