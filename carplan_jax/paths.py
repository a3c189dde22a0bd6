"""Where the project's files are, resolved from the installed package.

`ROOT` is the directory that holds `carplan_jax/` and `waymax_lite/` (in a
checkout: the repository, with `checkpoints/` and `configs/`). Every module
that names a file of the project resolves it from here, so moving a module
inside the package cannot change what it finds.
"""

import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]

__all__ = ["ROOT"]
