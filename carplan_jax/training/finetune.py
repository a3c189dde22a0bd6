"""Closed-loop fine-tuning: a trained policy trained further on the states it visits.

    carplan finetune --checkpoint DIR --workdir runs/ft [--rounds R]
                     [--steps-per-round K] [--scenes-per-round N] [--share S]

Rounds of: roll the current policy out on fresh `synthetic-train` scenes (the
evaluation's rollout; half of them with reactive IDM agents, half with log
replay), relabel the visited states (`relabel`: targets that return from each
visited state to the logged route), then train `steps_per_round` steps on
batches of which `share` are relabelled samples of this round's pool and the
rest imitation samples of the run's sample store, with the same loss,
optimizer, validation and exports as `carplan train`.

The run is one `training.loop.train` run in `workdir` (checkpoints, `log.jsonl`,
closed-loop dev selection, `policy_best/`), stopped at each round's end
(`stop_after`) and resumed for the next. A round's pool is written to
`workdir/pools/round_<r>.npz` before its steps (and deleted after them), and the
batches of a step are a function of the step, so a killed run resumes with the
same pools and batches.
The fine-tuning settings are recorded in `workdir/finetune.json`; resuming with
other settings is an error. `share=0` spends the rounds on imitation alone (the
control: the same schedule without the closed loop; it collects no pools). A DPE
model fine-tuned from a policy export (which has no DispHead) runs without the
displacement loss (`loss.w_disp=0`, unless `--set` says otherwise).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np

from carplan_jax.training.relabel import RelabelConfig

__all__ = [
    "FINETUNE_DEFAULTS",
    "FinetuneConfig",
    "finetune",
    "mixed_batches",
    "round_scenes",
    "run_config",
]

# Train settings of a fine-tuning run unless `--set` says otherwise: a lower
# peak learning rate with a short warmup (the policy is trained already).
FINETUNE_DEFAULTS = (
    "optim.learning_rate=0.0002",
    "optim.warmup_steps=100",
    "train.closed_loop_every=500",
    "train.eval_every=500",
)


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Settings of a closed-loop fine-tuning run.

    Attributes:
      rounds: collect-then-train rounds.
      steps_per_round: train steps per round.
      scenes_per_round: fresh `synthetic-train` scenes rolled out per round
        (the first half reactive, the second log replay).
      share: fraction of every batch taken from the round's relabelled pool.
      first_scene: `synthetic-train` index of round 0's first scene; round r
        uses `first_scene + r * scenes_per_round ...` (past the sample store's
        episodes, so the rollouts are on scenes the store does not hold).
      rollout_batch: scenes per rollout call.
      relabel: which visited states become samples (`RelabelConfig`).
    """

    rounds: int = 12
    steps_per_round: int = 500
    scenes_per_round: int = 128
    share: float = 0.5
    first_scene: int = 20_000_000
    rollout_batch: int = 16
    relabel: RelabelConfig = RelabelConfig()

    def __post_init__(self):
        if self.rounds < 1 or self.steps_per_round < 1 or self.rollout_batch < 1:
            raise ValueError(
                "FinetuneConfig needs rounds, steps_per_round, rollout_batch >= 1"
            )
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(
                f"FinetuneConfig.share must be in [0, 1], got {self.share}"
            )
        if self.share > 0 and self.scenes_per_round < 2:
            raise ValueError("FinetuneConfig.scenes_per_round must be >= 2")

    @property
    def num_steps(self) -> int:
        return self.rounds * self.steps_per_round


def mixed_batches(
    base: Iterator[Any],
    pool: Any | None,
    share: float,
    start_step: int,
    seed: int,
) -> Iterator[Any]:
    """Batches of `base` with their last `round(share * B)` samples replaced by
    samples of `pool` (drawn with `default_rng([seed, step])`: a function of the
    step, so a resumed run sees the same batches)."""
    step = start_step
    for batch in base:
        b = len(jax.tree.leaves(batch)[0])
        n = int(round(share * b)) if pool is not None else 0
        if n:
            size = len(jax.tree.leaves(pool)[0])
            rng = np.random.default_rng([seed, step])
            idx = rng.choice(size, n, replace=size < n)
            batch = jax.tree.map(
                lambda a, p, idx=idx, keep=b - n: np.concatenate(
                    [np.asarray(a)[:keep], np.asarray(p)[idx]]
                ),
                batch,
                pool,
            )
        yield batch
        step += 1


@functools.lru_cache(maxsize=2)
def _starting_params(checkpoint: pathlib.Path) -> tuple[dict[str, Any], Any]:
    """`(training params, config)` of a policy export or a train workdir: the
    workdir's selected training checkpoint when it has one (DispHead
    included), else the export's policy and prediction head; the config is the
    whole saved one (data, schedule and all). Read once per process (the run
    and its `init_params` share it)."""
    from carplan_jax import checkpointing, policy  # noqa: PLC0415
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax.training import loop  # noqa: PLC0415

    if (checkpoint / "checkpoints").is_dir() and (checkpoint / "config.json").exists():
        params, saved, _ = loop.restore_selected(checkpoint)
        return params, _config.from_dict(saved)
    export = policy.export_dir(checkpoint)
    params, _ = policy.load(export)
    # The whole saved config (its data and schedule too, not only the planning
    # sections `policy.load` keeps): fine-tuning continues the run's recipe.
    cfg = _config.from_dict(json.loads((export / "config.json").read_text()))
    out = {"policy": params}
    predictor = checkpointing.load_predictor(export)
    if predictor is not None:
        out["predictor"] = predictor
    return out, cfg


@functools.lru_cache(maxsize=4)
def _init_params_fn(checkpoint: str, cfg: Any):
    """`init_params(key) -> training params`: the checkpoint's, with the heads it
    does not carry (an export has no DispHead) initialised from `train.seed`.

    One function per (checkpoint, config) in a process, so that the rounds of a
    run, and a run resumed in the same process, reuse the compiled programs.
    """
    from carplan_jax import policy  # noqa: PLC0415

    start, _ = _starting_params(pathlib.Path(checkpoint))
    fresh = policy.init_train(jax.random.key(cfg.train.seed), cfg)
    init = {**fresh, **{k: v for k, v in start.items() if k in fresh}}
    init = jax.tree.map(np.asarray, init)

    def init_params(key):
        del key
        return jax.tree.map(jax.numpy.asarray, init)

    return init_params


def _latest_params(workdir: pathlib.Path) -> tuple[int | None, Any]:
    from carplan_jax import checkpointing  # noqa: PLC0415

    if not (workdir / "checkpoints").is_dir():
        return None, None
    manager = checkpointing.open_manager(workdir / "checkpoints", read_only=True)
    try:
        step = checkpointing.latest_step(manager)
        if step is None:
            return None, None
        return int(step), checkpointing.restore_params(manager, step)[0]
    finally:
        manager.close()


def round_scenes(fcfg: FinetuneConfig, round_no: int) -> tuple[int, list[Any]]:
    """`(first index, states)` of round `round_no`'s `synthetic-train` scenes:
    indices `first .. first + scenes_per_round - 1`, less the scenes the
    generator rejects (`GenerationError`, skipped as the sample store skips
    them), so that rounds never share a scene."""
    from waymax_lite import synthetic  # noqa: PLC0415

    first = fcfg.first_scene + round_no * fcfg.scenes_per_round
    scenes = []
    for index in range(first, first + fcfg.scenes_per_round):
        try:
            scenes.append(synthetic.generate_scenario("synthetic-train", index)[0])
        except synthetic.GenerationError:
            continue
    return first, scenes


def _collect(params: Any, cfg: Any, fcfg: FinetuneConfig, round_no: int):
    """The round's relabelled pool (`types.Batch`) and its statistics."""
    from carplan_jax.training import relabel  # noqa: PLC0415

    first, scenes = round_scenes(fcfg, round_no)
    n = len(scenes)
    parts, stats = [], {"scenes": n}
    for agents, part in (("idm", scenes[: n // 2]), ("log", scenes[n // 2 :])):
        batch, st = relabel.visited_samples(
            params,
            cfg,
            part,
            agents=agents,
            relabel_config=fcfg.relabel,
            batch_size=fcfg.rollout_batch,
            seed=first,
        )
        parts.append(batch)
        stats[agents] = {
            "visited": int(st["keep"].size),
            "kept": int(st["keep"].sum()),
            "offset_m_mean": float(np.mean(st["offset_m"])),
            "offset_m_p95": float(np.percentile(st["offset_m"], 95)),
        }
    pool = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return pool, stats


def run_config(
    base: Any,
    finetune_config: FinetuneConfig,
    overrides: Sequence[str] = (),
    *,
    has_disp_head: bool = True,
) -> Any:
    """The config of a fine-tuning run of a source trained with `base`:
    `FINETUNE_DEFAULTS`, then `loss.w_disp=0` for a DPE model whose source has
    no DispHead, then `overrides`; `train.num_steps` covers every round."""
    from carplan_jax import config as _config  # noqa: PLC0415

    implied = []
    if base.model.use_dpe and not has_disp_head:
        # A fresh DispHead's loss would dominate the first steps (about 45 of a
        # total of 58 on `checkpoints/carplan_cpu`) and its gradient would
        # reshape the trained encoder: without the source's head, no L_disp.
        implied.append("loss.w_disp=0")
    steps = f"train.num_steps={finetune_config.num_steps}"
    return _config.override(base, [*FINETUNE_DEFAULTS, *implied, *overrides, steps])


def finetune(
    checkpoint: str | pathlib.Path,
    workdir: str | pathlib.Path,
    finetune_config: FinetuneConfig = FinetuneConfig(),
    overrides: Sequence[str] = (),
    *,
    progress: bool = True,
) -> dict[str, Any]:
    """Fine-tunes the policy of `checkpoint` closed loop (resumable; see the module
    docstring). Returns the last round's `train` summary plus `rounds`, the
    per-round pool statistics (also written to `workdir/train_summary.json`,
    as `carplan ablate` writes its cells')."""
    from carplan_jax import config as _config  # noqa: PLC0415
    from carplan_jax import data  # noqa: PLC0415
    from carplan_jax.training import loop  # noqa: PLC0415
    from carplan_jax.training import task as _task  # noqa: PLC0415

    fcfg = finetune_config
    checkpoint = pathlib.Path(checkpoint).absolute()
    workdir = pathlib.Path(workdir).absolute()
    start, base_cfg = _starting_params(checkpoint)
    cfg = run_config(base_cfg, fcfg, overrides, has_disp_head="disp_head" in start)
    record = {
        "checkpoint": str(checkpoint),
        "finetune": _config.to_dict(fcfg),
        "overrides": list(overrides),
    }
    workdir.mkdir(parents=True, exist_ok=True)
    record_file = workdir / "finetune.json"
    if record_file.exists():
        saved = json.loads(record_file.read_text())
        if saved != json.loads(json.dumps(record)):
            diffs = [
                k for k in record if saved.get(k) != json.loads(json.dumps(record[k]))
            ]
            raise ValueError(
                f"{workdir} is a fine-tuning run with other settings "
                f"({', '.join(diffs)} differ from {record_file}); use another --workdir"
            )
    else:
        record_file.write_text(json.dumps(record, indent=1))

    base_task = _task.make_task(cfg, progress=progress, background=True)
    init_params = _init_params_fn(str(checkpoint), cfg)
    init = init_params(None)

    pools = workdir / "pools"
    pools.mkdir(exist_ok=True)
    stats_file = workdir / "rounds.json"
    all_stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    summary: dict[str, Any] = {}
    for r in range(fcfg.rounds):
        end = (r + 1) * fcfg.steps_per_round
        latest, params = _latest_params(workdir)
        if latest is not None and latest >= end:
            continue
        pool = None
        if fcfg.share > 0:
            path = pools / f"round_{r:03d}.npz"
            if path.exists():
                pool = data.load_table(str(path), _task.example_batch(cfg)).samples
            else:
                now = init if params is None else params
                pool, stats = _collect(now["policy"], cfg, fcfg, r)
                data.save_table(str(path), data.SampleTable(pool))
                all_stats[str(r)] = {"step": latest or 0, **stats}
                stats_file.write_text(json.dumps(all_stats, indent=1))
                if progress:
                    print(f"round {r}: {stats}", flush=True)

        def batches(start_step, pool=pool):
            return mixed_batches(
                base_task.train_batches(start_step),
                pool,
                fcfg.share,
                start_step,
                cfg.train.seed,
            )

        task = dataclasses.replace(
            base_task, init_params=init_params, train_batches=batches
        )
        summary = loop.train(cfg, workdir, task=task, progress=progress, stop_after=end)
        # A finished round's pool is never read again (a resume starts after it).
        (pools / f"round_{r:03d}.npz").unlink(missing_ok=True)
    summary["rounds"] = all_stats
    from carplan_jax.studies.adopt import write_json  # noqa: PLC0415

    write_json(workdir / "train_summary.json", summary)
    return summary
