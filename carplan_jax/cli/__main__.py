"""`python -m carplan_jax.cli ...` runs the `carplan` command."""

import sys

from carplan_jax.cli.commands import main

sys.exit(main())
