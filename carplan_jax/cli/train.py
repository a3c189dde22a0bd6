"""`carplan train`: the command line over `train.train(config, workdir)`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from carplan_jax import checkpointing, data
from carplan_jax import config as _config
from carplan_jax.training.loop import TrainingError, train

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="carplan train", description="Train CarPLAN (resumes automatically)."
    )
    p.add_argument(
        "--config",
        default="cpu",
        help="preset name (paper, cpu, tiny) or configs/<name>.py",
    )
    p.add_argument("--workdir", required=True, help="run directory, e.g. runs/cpu")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. model.dim=64",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total training steps (= --set train.num_steps=N)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """`carplan train --config <name|file> --workdir <dir> [--set k=v] [--steps N]`.

    Returns:
      Process exit status: 0 on success, 2 for a bad command line/config,
      1 for a training error (data, checkpoint mismatch, NaN).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":
        argv = argv[1:]
    args = _build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"train.num_steps={args.steps}")
    try:
        cfg = _config.load_config(args.config, overrides)
    except (ValueError, TypeError) as e:
        print(f"carplan train: bad config: {e}", file=sys.stderr)
        return 2
    try:
        summary = train(cfg, args.workdir, progress=not args.no_progress)
    except (TrainingError, checkpointing.CheckpointError, data.DataError) as e:
        print(f"carplan train: error: {e}", file=sys.stderr)
        return 1
    print(
        json.dumps(
            {k: summary[k] for k in ("step", "val", "input_share", "samples_per_s")}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
