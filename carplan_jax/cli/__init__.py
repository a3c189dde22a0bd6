"""The `carplan` command line: `main` (eval, export, demo, ablate, compare-runs) in
`commands`, `carplan finetune` in `finetune`,
`carplan train` in `train`."""

from carplan_jax.cli.commands import main

__all__ = ["main"]
