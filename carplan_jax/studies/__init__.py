"""Studies over many runs: the ablation (`ablate`), its tables (`tables`), and the
closed-loop dev learning curves of any runs (`curves`)."""

from carplan_jax.studies import ablate, curves, tables

__all__ = ["ablate", "curves", "tables"]
