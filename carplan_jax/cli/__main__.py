"""`python -m carplan_jax.cli ...` runs the `carplan` command."""

import sys

from carplan_jax.cli.main import main

sys.exit(main())
