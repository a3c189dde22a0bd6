"""`carplan finetune`: the command line over `training.finetune.finetune`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence

from carplan_jax import checkpointing, data
from carplan_jax.training import finetune as _finetune
from carplan_jax.training.loop import TrainingError
from carplan_jax.training.relabel import RelabelConfig

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    d = _finetune.FinetuneConfig()
    p = argparse.ArgumentParser(
        prog="carplan finetune",
        description="Fine-tune a trained CarPLAN on the states it visits in closed "
        "loop (resumes automatically).",
    )
    p.add_argument(
        "--checkpoint",
        required=True,
        help="a policy export or a `carplan train` workdir",
    )
    p.add_argument("--workdir", required=True, help="run directory, e.g. runs/ft")
    p.add_argument("--rounds", type=int, default=d.rounds)
    p.add_argument("--steps-per-round", type=int, default=d.steps_per_round)
    p.add_argument("--scenes-per-round", type=int, default=d.scenes_per_round)
    p.add_argument(
        "--share",
        type=float,
        default=d.share,
        help="share of each batch from the relabelled pool (0: imitation only)",
    )
    p.add_argument(
        "--max-offset",
        type=float,
        default=d.relabel.max_offset_m,
        help="visited states farther from the log [m] are not kept",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override on top of the checkpoint's config and "
        + ", ".join(_finetune.FINETUNE_DEFAULTS),
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Returns 0 on success, 2 for a bad command line / config, 1 for a run error."""
    args = _build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        fcfg = _finetune.FinetuneConfig(
            rounds=args.rounds,
            steps_per_round=args.steps_per_round,
            scenes_per_round=args.scenes_per_round,
            share=args.share,
            relabel=dataclasses.replace(RelabelConfig(), max_offset_m=args.max_offset),
        )
    except ValueError as e:
        print(f"carplan finetune: bad settings: {e}", file=sys.stderr)
        return 2
    try:
        summary = _finetune.finetune(
            args.checkpoint,
            args.workdir,
            fcfg,
            args.overrides,
            progress=not args.no_progress,
        )
    except (TrainingError, checkpointing.CheckpointError, data.DataError) as e:
        print(f"carplan finetune: error: {e}", file=sys.stderr)
        return 1
    except (ValueError, TypeError) as e:
        print(f"carplan finetune: {e}", file=sys.stderr)
        return 2
    keys = ("step", "selected_step", "val", "rounds")
    print(json.dumps({k: summary[k] for k in keys if k in summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
