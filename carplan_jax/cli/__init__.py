"""The `carplan` command line: `main` (train, eval, export, demo, ablate) in `commands`,
`carplan train` in `train`."""

from carplan_jax.cli.commands import main

__all__ = ["main"]
