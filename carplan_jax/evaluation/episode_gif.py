"""One closed-loop episode of CarPLAN as a GIF, with its plans and experts."""

from __future__ import annotations

import pathlib

import jax
import numpy as np

from carplan_jax.evaluation import closed_loop
from waymax_lite import datatypes, rollout

__all__ = ["render_episode_gif"]


def render_episode_gif(
    params, config, state, path: pathlib.Path, agents="idm", replan_every=1, title=""
) -> pathlib.Path:
    """Rolls out one scenario with CarPLAN and writes a GIF with its plans.

    Each frame draws the plan being tracked at that step and the experts the
    router chose for the selected query in every MoE layer.
    """
    from waymax_lite import viz  # noqa: PLC0415  (matplotlib)

    actor = closed_loop.carplan_actor(config, replan_every)
    cfg = rollout.RolloutConfig(agents=agents, record_actor_state=True)
    inputs = closed_loop.scenario_inputs(state, config)
    out = jax.jit(lambda s, p: rollout.rollout(s, actor, cfg, p))(
        state, (params, inputs)
    )
    out = jax.tree.map(np.asarray, out)
    plans = out.actor_states.plan.xy  # (S, H, 2)
    experts = out.actor_states.extra["experts"]  # (S, L, E)
    m = out.metrics

    def text(t: int) -> str:
        i = t - datatypes.CURRENT_INDEX
        if i < 0 or i >= len(plans):
            return title
        layers = " ".join(
            f"L{j + 1}:{','.join(map(str, np.flatnonzero(experts[i, j])))}"
            for j in range(experts.shape[1])
        )
        flags = ("COLLISION " if m.overlap[i] else "") + (
            "OFFROAD " if m.offroad[i] else ""
        )
        return f"{title} {flags}progress {m.progress[i]:.2f}\nexperts {layers}"

    frames = viz.render_rollout(
        out.final_state, t_start=datatypes.CURRENT_INDEX, plans=plans, texts=text
    )
    return viz.save_gif(frames, path)
