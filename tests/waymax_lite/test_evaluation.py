"""Episode scoring, aggregation and intention labels on hand-made cases."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import evaluation as ev

S = 80  # scored steps, t = 10..89


def _episode(prog_last=1.0, prog_max=None, collide_at=None, offroad_at=None):
    """Per-step arrays of one episode: linear progress up to `prog_max`."""
    prog_max = prog_last if prog_max is None else prog_max
    progress = np.linspace(0.1, prog_max, S)
    progress[-1] = prog_last
    overlap = np.zeros(S)
    offroad = np.zeros(S)
    if collide_at is not None:
        overlap[collide_at] = 1.0
    if offroad_at is not None:
        offroad[offroad_at] = 1.0
    return overlap, offroad, progress, np.ones(S, bool)


def _stack(*episodes):
    return tuple(np.stack(x) for x in zip(*episodes, strict=True))


EPISODE_FN = jax.jit(ev.episode_results)


def test_episode_results_known_values():
    eps = _stack(
        _episode(prog_last=0.96),  # all AR
        _episode(prog_last=0.5, prog_max=0.88),  # went back: AR@.75..85, PR=.5
        _episode(prog_last=1.0, collide_at=79),  # collision at the very end
        _episode(prog_last=0.99, offroad_at=3),  # offroad early
        _episode(prog_last=0.80),  # > 0.75 only; 0.80 is not > 0.80
    )
    out = EPISODE_FN(*eps)
    np.testing.assert_array_equal(out["CR"], [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(out["OR"], [0, 0, 0, 1, 0])
    np.testing.assert_allclose(out["PR"], [0.96, 0.5, 1.0, 0.99, 0.80], rtol=1e-6)
    np.testing.assert_array_equal(out["AR@0.75"], [1, 1, 0, 0, 1])
    np.testing.assert_array_equal(out["AR@0.80"], [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(out["AR@0.85"], [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(out["AR@0.90"], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(out["AR@0.95"], [1, 0, 0, 0, 0])
    np.testing.assert_allclose(out["AR[95:75]"], [1, 0.6, 0, 0, 0.2], rtol=1e-6)
    # No-jit gives the same.
    eager = ev.episode_results(*eps)
    for k in ev.EPISODE_KEYS:
        np.testing.assert_array_equal(eager[k], out[k])


def test_episode_results_invalid_steps_count_as_zero():
    overlap, offroad, progress, valid = _episode(prog_last=0.97, collide_at=5)
    valid[5] = False  # the collision step is invalid: ignored
    valid[-1] = False  # the last step is invalid: PR = 0 (masked value)
    out = ev.episode_results(overlap, offroad, progress, valid)
    assert float(out["CR"]) == 0.0
    assert float(out["PR"]) == 0.0
    assert float(out["AR@0.95"]) == 1.0  # progress > 0.95 at step 78


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_episode_results_batch_dims(batch):
    rng = np.random.default_rng(0)
    shape = batch + (S,)
    ov = (rng.uniform(size=shape) > 0.99).astype(np.float32)
    off = (rng.uniform(size=shape) > 0.995).astype(np.float32)
    prog = np.sort(rng.uniform(size=shape), axis=-1).astype(np.float32)
    valid = rng.uniform(size=shape) > 0.05
    out = EPISODE_FN(ov, off, prog, valid)
    flat = [
        EPISODE_FN(o, f, p, v)
        for o, f, p, v in zip(
            ov.reshape(-1, S),
            off.reshape(-1, S),
            prog.reshape(-1, S),
            valid.reshape(-1, S),
            strict=True,
        )
    ]
    for k in ev.EPISODE_KEYS:
        assert out[k].shape == batch
        np.testing.assert_array_equal(
            np.asarray(out[k]).reshape(-1), [float(f[k]) for f in flat]
        )


def test_aggregate_known_values():
    eps = _stack(
        _episode(prog_last=0.96),  # class 1 straight: AR 1
        _episode(prog_last=0.80),  # class 1: AR[95:75] 0.2
        _episode(prog_last=1.0, collide_at=10),  # class 2 left: 0
        _episode(prog_last=0.99, offroad_at=3),  # class 4 U-turn: 0
    )
    per = {k: np.asarray(v) for k, v in ev.episode_results(*eps).items()}
    intention = np.array([1, 1, 2, 4])
    agg = ev.aggregate(per, intention)
    assert agg["num_episodes"] == 4
    np.testing.assert_allclose(agg["OR"], 25.0)
    np.testing.assert_allclose(agg["CR"], 25.0)
    np.testing.assert_allclose(agg["PR"], 100 * (0.96 + 0.80 + 1.0 + 0.99) / 4, 1e-5)
    np.testing.assert_allclose(agg["AR@0.75"], 50.0)
    np.testing.assert_allclose(agg["AR@0.95"], 25.0)
    np.testing.assert_allclose(agg["AR[95:75]"], 100 * (1 + 0.2) / 4, 1e-6)
    pc = agg["per_class"]
    assert pc["stationary_"]["count"] == 0 and pc["stationary_"]["AR[95:75]"] is None
    assert pc["turning_right"]["count"] == 0
    np.testing.assert_allclose(pc["straight_"]["AR[95:75]"], 60.0, 1e-6)
    assert pc["straight_"]["count"] == 2
    np.testing.assert_allclose(pc["turning_left"]["CR"], 100.0)
    # mAR over the 3 present classes only: (60 + 0 + 0) / 3 = 20, not / 5.
    np.testing.assert_allclose(agg["mAR[95:75]"], 20.0, 1e-6)
    np.testing.assert_allclose(agg["class_mean"]["OR"], 100 / 3, 1e-6)
    # JSON-friendly as is.
    json.dumps(agg)


def test_aggregate_per_class_with_an_offroad_episode_in_every_class():
    # Class c: c + 2 episodes, the first off-road (and collided for c >= 1),
    # the rest clean with full progress.
    episodes, intention = [], []
    for c in range(len(ev.INTENTION_CLASSES)):
        for i in range(c + 2):
            off = 5 + c if i == 0 else None
            collide = 20 if (i == 0 and c >= 1) else None
            episodes.append(_episode(prog_last=1.0, offroad_at=off, collide_at=collide))
            intention.append(c)
    per = {k: np.asarray(v) for k, v in EPISODE_FN(*_stack(*episodes)).items()}
    agg = ev.aggregate(per, np.array(intention))
    shares = []
    for c, name in enumerate(ev.INTENTION_CLASSES):
        n = c + 2
        pc = agg["per_class"][name]
        assert pc["count"] == n
        np.testing.assert_allclose(pc["OR"], 100.0 / n, rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(pc["CR"], 100.0 * (c >= 1) / n, rtol=1e-6)
        np.testing.assert_allclose(pc["AR[95:75]"], 100.0 * (n - 1) / n, rtol=1e-6)
        shares.append(100.0 / n)
    np.testing.assert_allclose(agg["class_mean"]["OR"], np.mean(shares), rtol=1e-6)
    np.testing.assert_allclose(agg["OR"], 100.0 * 5 / len(intention), rtol=1e-6)


def test_aggregate_rejects_bad_input():
    per = {k: np.zeros(3) for k in ev.EPISODE_KEYS}
    with pytest.raises(ValueError, match="episodes"):
        ev.aggregate(per, np.zeros(2, int))
    with pytest.raises(ValueError, match="intention"):
        ev.aggregate(per, np.array([0, 1, 7]))


def test_results_table_and_json(tmp_path):
    eps = _stack(_episode(prog_last=0.96), _episode(prog_last=0.5, collide_at=3))
    per = ev.episode_results(*eps)
    agg = ev.aggregate(per, np.array([0, 1]))
    table = ev.results_table({"log (non-reactive)": agg, "other": agg})
    lines = table.strip().splitlines()
    assert lines[0] == "| Model | mAR[95:75] | AR[95:75] | OR | CR | PR |"
    assert lines[2].startswith("| log (non-reactive) | 50.00 | 50.00 | 0.00 | 50.00 |")
    assert len(lines) == 4
    wide = ev.results_table({"x": agg}, include_ar_tau=True)
    assert "AR@0.75" in wide.splitlines()[0] and "AR@0.95" in wide.splitlines()[0]
    payload = {"summary": agg, "arr": jnp.arange(3), "nan": float("nan")}
    obj = ev.to_json(payload)
    assert obj["arr"] == [0, 1, 2] and obj["nan"] is None
    text = ev.dumps_json(payload, path=str(tmp_path / "r.json"))
    assert json.loads((tmp_path / "r.json").read_text()) == json.loads(text)
    assert json.loads(text)["summary"]["mAR[95:75]"] == pytest.approx(50.0)


# ------------------------------------------------------------------ intention


def _arc(radius, angle, left=True, straight_before=20.0, n=91):
    """A constant-speed path: straight, then an arc of `angle` [rad]."""
    total = straight_before + radius * angle
    s = np.linspace(0, total, n)
    xy = np.zeros((n, 2))
    yaw = np.zeros(n)
    sign = 1.0 if left else -1.0
    for i, si in enumerate(s):
        if si <= straight_before:
            xy[i] = [si, 0.0]
        else:
            phi = (si - straight_before) / radius
            xy[i] = [
                straight_before + radius * np.sin(phi),
                sign * radius * (1 - np.cos(phi)),
            ]
            yaw[i] = sign * phi
    return xy, yaw


@pytest.mark.parametrize(
    "xy_yaw, expected",
    [
        (_arc(1e6, 0.0), ev.STRAIGHT),  # 20 m straight
        (_arc(200.0, 0.15), ev.STRAIGHT),  # gentle curve, kappa 0.005
        (_arc(10.0, np.pi / 2), ev.TURNING_LEFT),  # kappa 0.1, dyaw 1.57
        (_arc(10.0, np.pi / 2, left=False), ev.TURNING_RIGHT),
        (_arc(20.0, np.pi / 2), ev.TURNING_LEFT),  # kappa 0.05 with dyaw > 0.2
        (_arc(4.0, np.pi), ev.UTURN_LEFT),  # kappa 0.25
        (_arc(4.0, np.pi, left=False), ev.TURNING_RIGHT),  # right U-turn relabelled
    ],
)
def test_intention_class_synthetic(xy_yaw, expected):
    xy, yaw = xy_yaw
    assert ev.intention_class(xy, yaw, np.ones(len(xy), bool)) == expected


def test_intention_class_stationary_and_invalid():
    xy = np.stack([np.linspace(0, 2.5, 91), np.zeros(91)], -1)
    assert ev.intention_class(xy, np.zeros(91), None) == ev.STATIONARY
    # A long straight log whose far points are invalid counts only valid points.
    xy = np.stack([np.linspace(0, 50, 91), np.zeros(91)], -1)
    valid = np.zeros(91, bool)
    valid[:4] = True  # 1.7 m covered
    assert ev.intention_class(xy, np.zeros(91), valid) == ev.STATIONARY
    assert ev.intention_class(xy, np.zeros(91), np.ones(91, bool)) == ev.STRAIGHT
    assert len(ev.INTENTION_CLASSES) == 5 and ev.INTENTION_CLASSES[4] == "U-turn_left"


def test_intention_real_scene(womd_example_path):
    from waymax_lite import io

    state = next(iter(io.load_womd(womd_example_path)))
    sdc = int(np.argmax(np.asarray(state.object_metadata.is_sdc)))
    log = state.log_trajectory
    xy = np.stack([np.asarray(log.x)[sdc], np.asarray(log.y)[sdc]], -1)
    c = ev.intention_class(xy, np.asarray(log.yaw)[sdc], np.asarray(log.valid)[sdc])
    # The logged SDC turns left: its yaw goes from -1.96 to -0.44 rad (+1.5).
    assert c == ev.TURNING_LEFT
