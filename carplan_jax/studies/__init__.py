"""Studies over many runs: the ablation (`ablate`: variants x seeds, bootstrap)."""

from carplan_jax.studies import ablate

__all__ = ["ablate"]
