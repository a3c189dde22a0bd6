"""The `carplan` command line: `main` (train, eval, export, demo, ablate)."""

from carplan_jax.cli.main import main

__all__ = ["main"]
