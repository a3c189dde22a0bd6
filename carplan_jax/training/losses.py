"""CarPLAN training losses; every term is reported separately.

  L_total = w_reg L_reg + w_cls L_cls            (L_plan, PLUTO's target-mode rule)
          + w_ref_free L_ref_free                 (fallback head, PLUTO)
          + w_disp L_disp                         (DPE, if model.use_dpe)
          + L_bal                                 (alpha * sum over MoE layers)
          + L_z                                   (z_alpha * sum over MoE layers)
          + w_pred L_pred                         (if model.use_aux_prediction)
          + w_drivable L_drivable                 (PLUTO's drivable-area cost)

L_drivable is PLUTO's L_col (`carplan_jax.training.drivable`) on the target mode (or on
every valid mode with `loss.drivable_all_modes`), for samples whose AV currently
stands on the drivable area. L_z is ST-MoE's router z-loss.

Target mode (PLUTO): r* = the valid reference line closest to
the last valid logged AV future point; k* = clip(floor(s / bin), 0, K-1) with s
that point's arc length along r* and bin = line length / K. Only the target mode
is regressed; the scores get a cross-entropy towards (r*, k*). Samples without a
valid reference line train only the fallback head.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from carplan_jax import policy as _policy
from carplan_jax import types
from carplan_jax.config import ExperimentConfig
from carplan_jax.model import disp_head as _disp_head
from carplan_jax.model import moe
from carplan_jax.training import drivable as _drivable


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """Elementwise smooth-L1 (Huber / beta)."""
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    m = mask.astype(values.dtype)
    return jnp.sum(values * m) / jnp.maximum(jnp.sum(m), 1.0)


def to_raw(traj5: jax.Array) -> jax.Array:
    """(x, y, yaw, vx, vy) -> (x, y, cos, sin, vx, vy)."""
    yaw = traj5[..., 2]
    return jnp.concatenate(
        [
            traj5[..., :2],
            jnp.cos(yaw)[..., None],
            jnp.sin(yaw)[..., None],
            traj5[..., 3:5],
        ],
        -1,
    )


def target_mode(
    targets: types.Targets, features: types.Features, config: ExperimentConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """PLUTO's target (r*, k*) per sample `(...)`, and whether one exists."""
    fc, k = config.features, config.model.num_modes
    s, d = targets.ref_projection[..., 0], targets.ref_projection[..., 1]
    ok = features.ref_mask
    r_star = jnp.argmin(jnp.where(ok, d, jnp.inf), -1)
    s_star = jnp.take_along_axis(s, r_star[..., None], -1)[..., 0]
    bin_len = fc.ref_points * fc.ref_spacing / k
    k_star = jnp.clip(jnp.floor(s_star / bin_len), 0, k - 1).astype(jnp.int32)
    has = ok.any(-1) & targets.av_future_valid.any(-1)
    return r_star.astype(jnp.int32), k_star, has


def compute_loss(
    params: dict[str, Any],
    batch: types.Batch,
    rng: jax.Array,
    config: ExperimentConfig,
    *,
    deterministic: bool = False,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and per-term metrics of a batch `(B, ...)`.

    Args:
      params: `policy.init_train` params {'policy', 'disp_head', 'predictor'}.
      batch: `types.Batch` with one leading batch dim.
      rng: dropout key.
      config: the experiment config.
      deterministic: disable dropout (evaluation losses).

    Returns:
      `(loss, metrics)`; metrics hold every term (unweighted) and the total.
    """
    mc, lc = config.model, config.loss
    beta = lc.smooth_l1_beta
    f, tg = batch.features, batch.targets
    out, ex = _policy.apply_net(
        params["policy"], f, config, rng=rng, deterministic=deterministic
    )
    gt = to_raw(tg.av_future)  # (B, T, 6)
    fut_valid = tg.av_future_valid
    r_star, k_star, has = target_mode(tg, f, config)
    b = jnp.arange(gt.shape[0])
    pred = ex.traj_raw[b, r_star, k_star]  # (B, T, 6)
    reg_mask = fut_valid & has[:, None]
    l_reg = _masked_mean(smooth_l1(pred - gt, beta).sum(-1), reg_mask)
    r, k = out.logits.shape[-2:]
    logp = jax.nn.log_softmax(out.logits.reshape(-1, r * k), -1)
    label = r_star * k + k_star
    nll = -jnp.take_along_axis(logp, label[:, None], -1)[:, 0]
    l_cls = _masked_mean(nll, has)
    l_ref_free = _masked_mean(smooth_l1(ex.ref_free_raw - gt, beta).sum(-1), fut_valid)

    zero = jnp.zeros((), jnp.float32)
    l_disp = zero
    if mc.use_dpe:
        disp = _disp_head.DispHead(mc.dim, mc.num_future).apply(
            {"params": params["disp_head"]}, ex.scene
        )  # (B, N_a + M, T, 2)
        tgt = jnp.concatenate([tg.disp_agent, tg.disp_map], 1)
        use_agents = mc.dpe_target in ("agents", "both")
        use_map = mc.dpe_target in ("map", "both")
        mask = jnp.concatenate(
            [tg.disp_agent_valid & use_agents, tg.disp_map_valid & use_map], 1
        )
        err = smooth_l1((disp - tgt / mc.disp_scale), beta).sum(-1)
        l_disp = _masked_mean(err, mask)

    l_bal = zero
    for layer in range(mc.num_moe_layers):
        l_bal = l_bal + moe.balance_loss(
            out.router_probs[:, layer],
            out.router_selected[:, layer],
            out.mode_valid,
            mc.num_routed_active,
        )
    l_bal = lc.bal_alpha * l_bal
    l_z = zero
    for layer in range(mc.num_moe_layers):
        l_z = l_z + moe.router_z_loss(ex.router_logits[:, layer], out.mode_valid)
    l_z = lc.z_alpha * l_z

    l_drivable = zero
    if lc.w_drivable > 0:
        edges = (tg.edge_xy, tg.edge_dir, tg.edge_dir_prev, tg.edge_valid)
        sd0 = _drivable.signed_distance(jnp.zeros_like(tg.edge_xy[:, :1]), *edges)
        on_road = sd0[:, 0] < 0  # (B,)
        if lc.drivable_all_modes:
            trajs = ex.traj_raw  # (B, R, K, T, 6)
            steps = (
                fut_valid[:, None, None]
                & out.mode_valid[..., None]
                & on_road[:, None, None, None]
            )
            e = tuple(x[:, None, None] for x in edges)
        else:
            trajs, steps, e = pred, reg_mask & on_road[:, None], edges
        l_drivable = _drivable.drivable_loss(trajs, steps, *e)

    l_pred = zero
    if mc.use_aux_prediction:
        n_a = f.agent_pos.shape[1]
        p = _disp_head.AgentPredictor(mc.dim, mc.num_future).apply(
            {"params": params["predictor"]}, ex.scene[:, 1 : 1 + n_a]
        )
        cur = f.agent_pos[:, :, -1]
        a_gt = to_raw(tg.agent_future)
        a_gt = a_gt.at[..., :2].add(-cur[:, :, None])
        l_pred = _masked_mean(smooth_l1(p - a_gt, beta).sum(-1), tg.agent_future_valid)

    total = (
        lc.w_reg * l_reg
        + lc.w_cls * l_cls
        + lc.w_ref_free * l_ref_free
        + lc.w_disp * l_disp
        + l_bal
        + l_z
        + lc.w_pred * l_pred
        + lc.w_drivable * l_drivable
    )
    chosen = _policy.select(out)
    err = jnp.linalg.norm(chosen[..., :2] - tg.av_future[..., :2], axis=-1)
    best = jnp.argmax(out.logits.reshape(-1, r * k), -1)
    metrics = {
        "loss": total,
        "reg": l_reg,
        "cls": l_cls,
        "ref_free": l_ref_free,
        "disp": l_disp,
        "bal": l_bal,
        "z": l_z,
        "pred": l_pred,
        "drivable": l_drivable,
        "plan_ade": _masked_mean(err, fut_valid),
        "mode_acc": _masked_mean((best == label).astype(jnp.float32), has),
        "has_reference": has.mean(),
        **routing_stats(out, mc.num_routed_active),
    }
    return total, metrics


def routing_stats(out: types.PlannerOutput, top_k: int) -> dict[str, jax.Array]:
    """Health of the MoE routing over valid queries, pooled over layers.

    Returns `router_entropy` (mean entropy of the softmax scores, nats; log E
    when uniform, 0 when collapsed) and `topk_second_weight` (mean renormalised
    weight of the second-ranked expert; 0 when top-2 is in effect top-1). Both
    are 0 without MoE layers or with top-1.
    """
    probs = out.router_probs  # (B, L, R, K, E)
    if probs.shape[-4] == 0:
        z = jnp.zeros((), jnp.float32)
        return {"router_entropy": z, "topk_second_weight": z}
    valid = jnp.broadcast_to(out.mode_valid[:, None], probs.shape[:-1])
    ent = -jnp.sum(probs * jnp.log(jnp.maximum(probs, 1e-12)), -1)
    top = jax.lax.top_k(probs, max(top_k, 1))[0]
    second = (
        top[..., 1] / jnp.maximum(top.sum(-1), 1e-9)
        if top_k >= 2
        else jnp.zeros_like(ent)
    )
    return {
        "router_entropy": _masked_mean(ent, valid),
        "topk_second_weight": _masked_mean(second, valid),
    }
