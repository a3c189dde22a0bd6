"""Loss pieces with known answers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax.training import losses as L


def test_smooth_l1():
    x = jnp.array([-3.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(
        L.smooth_l1(x, 1.0), [2.5, 0.125, 0.0, 0.125, 1.5], rtol=1e-6
    )


def test_target_mode_rule(tiny_item, tiny_cfg):
    f, tg = tiny_item.features, tiny_item.targets
    # Line 0 valid; tiny: 12 points x 4 m = 48 m, 3 modes -> 16 m bins.
    proj = jnp.array([[40.0, 0.3], [1e9, 1e9]])
    r, k, has = L.target_mode(tg.replace(ref_projection=proj), f, tiny_cfg)
    assert (int(r), int(k), bool(has)) == (0, 2, True)
    proj = jnp.array([[5.0, 0.3], [1e9, 1e9]])
    r, k, _ = L.target_mode(tg.replace(ref_projection=proj), f, tiny_cfg)
    assert int(k) == 0
    f2 = f.replace(ref_valid=f.ref_valid.at[1, :3].set(True))
    proj = jnp.array([[20.0, 2.0], [3.0, 0.1]])
    r, k, _ = L.target_mode(tg.replace(ref_projection=proj), f2, tiny_cfg)
    assert (int(r), int(k)) == (1, 0)


def test_loss_without_reference_lines(tiny_params, tiny_item, tiny_cfg):
    f = tiny_item.features
    item = tiny_item.replace(features=f.replace(ref_valid=jnp.zeros_like(f.ref_valid)))
    batch = jax.tree.map(lambda x: x[None], item)
    loss, m = jax.jit(lambda p, b: L.compute_loss(p, b, jax.random.key(0), tiny_cfg))(
        tiny_params, batch
    )
    assert np.isfinite(float(loss))
    assert float(m["reg"]) == 0.0 and float(m["cls"]) == 0.0
    assert float(m["ref_free"]) > 0.0 and float(m["bal"]) == 0.0
