"""Two real JAX processes on this machine (`jax.distributed` on localhost, CPU
collectives over Gloo) train the `tiny` CarPLAN with the same global batch as one
process: each reads its own half of every batch, and the losses agree. Then they
evaluate closed loop, each rolling out its own scenarios, and report the summary
of one process."""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
THIS = pathlib.Path(__file__).resolve()

_SETS = [
    # A 4-scene pool, unshuffled, batch 4: 2 samples per process.
    "train.train_samples=0",
    "train.closed_loop_every=0",
    "train.synthetic_pool=4",
    "train.shuffle=false",
    "train.batch_size=4",
    # No held-out validation: its program would be one more compile per process.
    "train.eval_size=0",
    "train.eval_every=0",
    "train.ckpt_every=0",
    "train.num_steps=3",
    "train.log_every=1",
    # The perturbation draws per sample depend on the batch position only
    # through the key, which is global; switch it off anyway so the test is
    # about data placement and collectives.
    "augment.perturb_prob=0.0",
]


def _child(workdir: str, cache: str, out: str) -> None:
    import jax  # noqa: PLC0415

    from carplan_jax import config, data  # noqa: PLC0415
    from carplan_jax.training import loop as train  # noqa: PLC0415

    cfg = config.load_config("tiny", [*_SETS, f"train.cache_dir={cache}"])
    summary = train.train(cfg, workdir, progress=False)

    first = next(
        data.make_run_data(cfg.train, cfg.features, cache_dir=cache).train_batches(0)
    )
    from waymax_lite import cli, evaluation, rollout, runner  # noqa: PLC0415

    scenes = cli.iter_scenarios("synthetic-val", 3, indexed=True)
    res = runner.evaluate_policy(
        scenes,
        runner.builtin_sdc_actor("expert"),
        rollout.RolloutConfig(agents="idm"),
        batch_size=2,
        progress=False,
        episodes_path=pathlib.Path(workdir) / f"episodes{jax.process_index()}.jsonl",
    )
    log = pathlib.Path(workdir) / f"episodes{jax.process_index()}.jsonl"
    logged = log.read_text().splitlines()
    pathlib.Path(out).write_text(
        json.dumps(
            {
                "process": jax.process_index(),
                "processes": jax.process_count(),
                "devices": jax.device_count(),
                "step": summary["step"],
                "local_batch": int(first.targets.av_future.shape[0]),
                "first_target": np.asarray(first.targets.av_future[:, 5]).tolist(),
                "eval_summary": evaluation.to_json(res.summary),
                "eval_ids": res.scenario_ids,
                "eval_logged": [json.loads(x)["index"] for x in logged[1:]],
            }
        )
    )


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["JAX_PLATFORMS"] = "cpu"
    devices = "--xla_force_host_platform_device_count=1"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {devices}"  # + the suite's flags
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    for key in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(key, None)
    env.update(extra)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _losses(workdir: pathlib.Path) -> list[float]:
    log = [json.loads(x) for x in (workdir / "log.jsonl").read_text().splitlines()]
    return [e["loss"] for e in log if e["event"] == "train"]


@pytest.mark.slow
def test_two_processes_train_like_one(tmp_path):
    cache = tmp_path / "cache"
    cmd = lambda run, out: [  # noqa: E731
        sys.executable,
        str(THIS),
        str(tmp_path / run),
        str(cache),
        str(tmp_path / out),
    ]
    # One process first (it also fills the sample cache both hosts then read).
    subprocess.run(
        cmd("one", "one.json"), env=_env(), cwd=ROOT, check=True, timeout=900
    )
    port = _free_port()
    procs = [
        subprocess.Popen(
            cmd("two", f"two{i}.json"),
            env=_env(
                JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                JAX_NUM_PROCESSES="2",
                JAX_PROCESS_ID=str(i),
            ),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=900)[0].decode(errors="replace") for p in procs]
    for p, o in zip(procs, outs, strict=True):
        assert p.returncode == 0, o[-4000:]
    one = json.loads((tmp_path / "one.json").read_text())
    two = [json.loads((tmp_path / f"two{i}.json").read_text()) for i in range(2)]
    assert one["processes"] == 1 and one["local_batch"] == 4
    assert [t["process"] for t in two] == [0, 1]
    assert all(t["processes"] == 2 and t["devices"] == 2 for t in two)
    # Each host holds its own half of the global batch, in order.
    assert all(t["local_batch"] == 2 for t in two)
    np.testing.assert_allclose(
        two[0]["first_target"] + two[1]["first_target"], one["first_target"]
    )
    assert one["step"] == two[0]["step"] == 3
    # Same losses at every step (the reduction order differs across hosts).
    a, b = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert len(a) == len(b) == 3
    np.testing.assert_allclose(b, a, rtol=1e-4)
    assert a[0] != a[-1]  # the model did learn something between steps
    # The run's outputs are written once, by process 0.
    assert (tmp_path / "two" / "policy").is_dir()
    # Closed loop: scenario i on process i % 2, the summary over all of them
    # equal to the one process's, bit for bit.
    assert one["eval_logged"] == [0, 1, 2]
    assert [t["eval_logged"] for t in two] == [[0, 2], [1]]
    for t in two:
        assert t["eval_ids"] == one["eval_ids"]
        assert t["eval_summary"] == one["eval_summary"]


if __name__ == "__main__":
    _child(*sys.argv[1:4])
