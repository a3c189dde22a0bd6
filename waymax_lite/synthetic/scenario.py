"""The generator's entry points: scenes of a split, as arrays or states.

`generate_windows` simulates the traffic of scenario `index` of a split
(`simulate`), cuts and checks its windows (`windows`) and re-draws the
episode when none is accepted; `generate_windows_batch` does so for several
episodes stepped together. `generate_flat` / `generate_scenario` /
`generate_batch` give single-window scenes as flat arrays, a
`SimulatorState`, or a batched one.
"""

from __future__ import annotations

from waymax_lite.synthetic.assemble import stack_flat, state_from_flat
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.simulate import EpisodeKey, simulate, simulate_many
from waymax_lite.synthetic.windows import episode_windows

__all__ = [
    "GenerationError",
    "generate_batch",
    "generate_flat",
    "generate_scenario",
    "generate_windows",
    "generate_windows_batch",
]


class GenerationError(RuntimeError):
    """No attempt at a scenario yielded an accepted window."""


def generate_flat(split: str, index: int, cfg: SyntheticConfig = SyntheticConfig()):
    """Generates scenario `index` of `split` as a dict of numpy arrays + info."""
    return generate_windows(split, index, cfg)[0]


def generate_windows(
    split: str,
    index: int,
    cfg: SyntheticConfig = SyntheticConfig(),
    num_windows: int = 1,
    stride: int = 30,
):
    """Several WOMD-layout windows of one longer simulated episode.

    The traffic of scenario `index` is simulated for `91 + (num_windows - 1) *
    stride` logged steps; window w is the 91 steps starting at `w * stride`,
    assembled like a scenario of its own (objects, routes, lights and
    `sdc_paths` as seen from that window; current index 10). A window whose SDC
    leaves the map, goes off-road or overlaps another object is dropped; when
    all are dropped the episode is re-drawn (up to `cfg.max_attempts`).
    `num_windows=1` is exactly `generate_flat`.

    Returns:
      A non-empty list of `(flat, ScenarioInfo)`; `info.window` is w.

    Raises:
      GenerationError: when no attempt yields an accepted window.
    """

    if num_windows < 1 or stride < 1:
        raise ValueError(
            f"need num_windows >= 1 and stride >= 1, got {num_windows}, {stride}"
        )
    extra = (num_windows - 1) * stride
    last_err = None
    for attempt in range(cfg.max_attempts):
        ep = simulate(EpisodeKey(split, index, attempt), cfg, extra_steps=extra)
        out, last_err = episode_windows(cfg, ep, num_windows, stride, last_err)
        if out:
            return out
    raise GenerationError(f"scenario {index} of {split}: {last_err} in all attempts")


def generate_windows_batch(
    split: str,
    indices,
    cfg: SyntheticConfig = SyntheticConfig(),
    num_windows: int = 1,
    stride: int = 30,
) -> list:
    """`generate_windows` for several episodes, simulated together.

    The episodes' traffic is stepped in lockstep so that the array work of a
    step is shared; every episode (and each re-draw) is bit-identical to
    `generate_windows(split, index, cfg, num_windows, stride)`.

    Returns:
      One list per index, in order: its `(flat, ScenarioInfo)` windows, or
      `[]` where `generate_windows` raises `GenerationError`.
    """
    if num_windows < 1 or stride < 1:
        raise ValueError(
            f"need num_windows >= 1 and stride >= 1, got {num_windows}, {stride}"
        )
    indices = [int(i) for i in indices]
    extra = (num_windows - 1) * stride
    results = {i: [] for i in indices}
    last_err = dict.fromkeys(indices)
    pending = list(dict.fromkeys(indices))
    for attempt in range(cfg.max_attempts):
        if not pending:
            break
        eps = simulate_many(
            split, [(i, attempt) for i in pending], cfg, extra_steps=extra
        )
        retry = []
        for index, ep in zip(pending, eps, strict=True):
            out, last_err[index] = episode_windows(
                cfg, ep, num_windows, stride, last_err[index]
            )
            if out:
                results[index] = out
            else:
                retry.append(index)
        pending = retry
    return [results[i] for i in indices]


def generate_scenario(
    split: str, index: int, config: SyntheticConfig = SyntheticConfig()
):
    """Scenario `index` of `split` -> `(SimulatorState, ScenarioInfo)`.

    Deterministic: the same `(split, index, config)` gives bit-identical arrays.
    """
    flat, info = generate_flat(split, index, config)
    return state_from_flat(flat), info


def generate_batch(
    split: str,
    indices,
    config: SyntheticConfig = SyntheticConfig(),
    num_workers: int = 0,
):
    """Scenes `indices` of `split` -> `(SimulatorState (B, ...), [ScenarioInfo])`.

    `num_workers > 0` generates in a process pool (same results as serial).
    """
    indices = [int(i) for i in indices]
    if num_workers > 0:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(num_workers, mp_context=ctx) as ex:
            res = list(
                ex.map(
                    _flat_no_net,
                    [split] * len(indices),
                    indices,
                    [config] * len(indices),
                )
            )
    else:
        res = [generate_flat(split, i, config) for i in indices]
    flats = [r[0] for r in res]
    infos = [r[1] for r in res]
    return state_from_flat(stack_flat(flats)), infos


def _flat_no_net(split, index, config):
    """`generate_flat` for worker pools: the info without its network."""
    flat, info = generate_flat(split, index, config)
    info.network = None
    return flat, info
