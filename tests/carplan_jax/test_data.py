"""Tests of the host input pipeline: index schedules, host slices, prefetching."""

from __future__ import annotations

import pathlib
import threading
import time

import jax
import numpy as np
import pytest

from carplan_jax import data
from carplan_jax.data import prefetch


def test_endless_indices_are_fresh_and_pure():
    a = data.global_indices(3, 8, seed=1)
    b = data.global_indices(3, 8, seed=1)
    np.testing.assert_array_equal(a, b)
    seen = np.concatenate([data.global_indices(s, 8, seed=1) for s in range(10)])
    assert len(np.unique(seen)) == 80
    # Never the held-out range, and different seeds give disjoint streams.
    assert seen.min() >= data.HOLDOUT_SIZE
    other = np.concatenate([data.global_indices(s, 8, seed=2) for s in range(10)])
    assert not set(seen) & set(other)


@pytest.mark.parametrize("n,batch", [(10, 4), (8, 8), (5, 3)])
def test_finite_indices_cover_each_epoch(n, batch):
    steps = 4 * n  # several epochs
    flat = np.concatenate(
        [data.global_indices(s, batch, seed=0, num_examples=n) for s in range(steps)]
    )
    for e in range(len(flat) // n):
        epoch = flat[e * n : (e + 1) * n]
        np.testing.assert_array_equal(np.sort(epoch), np.arange(n))
    # Epochs are differently ordered (shuffled) and the order depends on the seed.
    assert not np.array_equal(flat[:n], flat[n : 2 * n]) or n < 3
    other = np.concatenate(
        [data.global_indices(s, batch, seed=7, num_examples=n) for s in range(steps)]
    )
    assert not np.array_equal(flat, other)


def test_unshuffled_indices_are_in_order():
    idx = data.global_indices(2, 4, seed=0, num_examples=6, shuffle=False)
    np.testing.assert_array_equal(idx, [2, 3, 4, 5])


def test_resume_schedule_equals_uninterrupted():
    full = [data.global_indices(s, 4, seed=3, num_examples=9) for s in range(12)]
    resumed = [data.global_indices(s, 4, seed=3, num_examples=9) for s in range(5, 12)]
    for a, b in zip(full[5:], resumed, strict=True):
        np.testing.assert_array_equal(a, b)


def test_host_slices_partition_the_global_batch():
    idx = np.arange(12) * 10
    parts = [data.host_slice(idx, i, 3) for i in range(3)]
    np.testing.assert_array_equal(np.concatenate(parts), idx)
    with pytest.raises(data.DataError, match="divisible"):
        data.host_slice(idx, 0, 5)


def test_empty_source_raises():
    with pytest.raises(data.DataError, match="empty"):
        data.global_indices(0, 2, seed=0, num_examples=0)


def test_stack_and_pad():
    samples = [{"a": np.full((2,), i), "b": {"c": np.float32(i)}} for i in range(3)]
    padded, valid = data.pad_batch(samples, 5)
    batch = data.stack(padded)
    assert batch["a"].shape == (5, 2) and batch["b"]["c"].shape == (5,)
    np.testing.assert_array_equal(batch["b"]["c"], [0, 1, 2, 2, 2])
    np.testing.assert_array_equal(valid, [1, 1, 1, 0, 0])


def test_prefetcher_keeps_order_and_bounds_the_queue():
    size = 2
    taken = [0]
    produced = []  # (item, batches the consumer had taken when it was made)

    def source():
        for i in range(20):
            produced.append((i, taken[0]))
            yield i

    out = []
    with data.Prefetcher(source(), size=size, transform=lambda x: x * 10) as it:
        # Let the producer run ahead until it must block on the full queue.
        deadline = time.monotonic() + 60.0
        while len(produced) < size + 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        for x in it:
            out.append(x)
            taken[0] += 1
    assert out == [i * 10 for i in range(20)]
    assert it.stats.batches == 20
    # Item i is made only after i - 1 is queued, and the queue holds at most
    # `size`: i <= taken + size + 1 (+1: a batch got but not yet counted).
    # An unbounded queue lets the producer make all 20 before any is taken.
    assert len(produced) == 20
    ahead = [i - t for i, t in produced]
    assert max(ahead) <= size + 1, produced
    assert max(ahead) >= size  # it did run ahead and fill the queue


def test_prefetcher_reraises_producer_errors():
    def source():
        yield 1
        raise data.DataError("broken shard")

    it = data.Prefetcher(source(), size=1)
    assert next(it) == 1
    with pytest.raises(data.DataError, match="broken shard"):
        next(it)
    it.close()


def test_prefetcher_close_stops_an_endless_producer():
    def source():
        i = 0
        while True:
            i += 1
            yield i

    it = data.Prefetcher(source(), size=1)
    next(it)
    it.close()
    assert not it._thread.is_alive()
    assert it._thread not in threading.enumerate()


def test_prefetcher_measures_producer_time(monkeypatch):
    # A fake clock that only the source advances (1 s per batch): the figures
    # are exact, whatever the machine's load (real timings: bench/bench_input.py).
    clock = [0.0]
    monkeypatch.setattr(prefetch.time, "perf_counter", lambda: clock[0])

    def slow():
        for i in range(3):
            clock[0] += 1.0
            yield i

    with data.Prefetcher(slow(), size=1) as it:
        assert list(it) == [0, 1, 2]
    assert it.stats.produce_s == 3.0
    assert 0.0 <= it.stats.wait_s <= 3.0
    assert it.stats.batches == 3


def test_expand_paths(tmp_path):
    for name in ("b.npz", "a.npz", "c.txt"):
        (tmp_path / name).write_text("x")
    paths = data.expand_paths(str(tmp_path / "*.npz"))
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["a.npz", "b.npz"]
    with pytest.raises(data.DataError, match="no readable data files"):
        data.expand_paths(str(tmp_path / "missing-*.tfrecord"))


def test_generate_states_refuses_the_benchmark_split():
    with pytest.raises(data.DataError, match="benchmark split"):
        data.generate_states([0], split=data.BENCHMARK_SPLIT)


def test_shard_source_builds_cached_samples_and_holds_out_eval(tmp_path):
    from carplan_jax import config as _config
    from carplan_jax import types
    from carplan_jax.training import loop as train
    from waymax_lite import io

    fc = _config.load_config("tiny").features
    states = data.generate_states([data.HOLDOUT_SIZE + i for i in range(3)])
    assert len(states) == 3
    io.write_shard(tmp_path / "a.npz", states[:2])
    io.write_shard(tmp_path / "b.npz", states[2:])
    tc = train.TrainConfig(
        data_source="shards",
        data_path=str(tmp_path / "*.npz"),
        batch_size=2,
        eval_size=1,
        eval_batch_size=1,
    )
    cache = tmp_path / "cache"
    rd = data.make_run_data(
        tc, fc, cache_dir=str(cache), process_index=0, process_count=1
    )
    assert rd.num_train == 2  # the first scene is the held-out set
    it = rd.train_batches(0)
    b0, b1 = next(it), next(it)
    assert isinstance(b0, types.Batch)
    assert b0.features.agent_pos.shape == (2, fc.num_agents, fc.num_history, 2)
    assert b0.targets.av_future.shape == (2, fc.num_future, 5)
    assert b0.features.ref_valid.any()
    # Resuming at step 1 yields exactly the batch of step 1.
    again = next(rd.train_batches(1))
    for x, y in zip(jax.tree.leaves(b1), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(x, y)
    ((ev, valid),) = rd.eval_batches()
    assert valid.tolist() == [True]
    assert not np.array_equal(ev.features.agent_pos[0], b0.features.agent_pos[0])
    assert not np.array_equal(ev.features.agent_pos[0], b0.features.agent_pos[1])
    # A second build reads the cached tables and gives identical samples.
    assert len(list(cache.glob("*.npz"))) == 2
    rd2 = data.make_run_data(
        tc, fc, cache_dir=str(cache), process_index=0, process_count=1
    )
    c0 = next(rd2.train_batches(0))
    for x, y in zip(jax.tree.leaves(b0), jax.tree.leaves(c0), strict=True):
        np.testing.assert_array_equal(x, y)


def test_unreadable_shard_is_a_data_error(tmp_path):
    from carplan_jax import config as _config
    from carplan_jax.training import loop as train

    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    tc = train.TrainConfig(data_source="shards", data_path=str(tmp_path / "*.npz"))
    fc = _config.load_config("tiny").features
    with pytest.raises(data.DataError, match="bad.npz"):
        data.make_run_data(tc, fc, cache_dir=None)


# ----------------------------------------------------------------------------
# The on-disk sample store (several windows per episode, written once).


def _tiny_features():
    from carplan_jax import config

    return config.load_config("tiny").features


def test_sample_store_writes_once_reuses_and_extends(tmp_path):
    fc = _tiny_features()
    kw = dict(windows=3, stride=10, scenes_per_shard=2, progress=False)
    store = data.write_sample_store(str(tmp_path), 8, fc, **kw)
    assert len(store) == 8 and sum(store.counts) >= 8
    root = pathlib.Path(store.root)
    shards = sorted(root.glob("shard-*"))
    assert shards and all((s / "meta.json").exists() for s in shards)
    stamps = {s.name: (s / "meta.json").stat().st_mtime_ns for s in shards}
    # Same key: nothing is regenerated.
    again = data.write_sample_store(str(tmp_path), 8, fc, **kw)
    assert again.root == store.root and again.counts == store.counts
    assert {s.name: (s / "meta.json").stat().st_mtime_ns for s in shards} == stamps
    # A larger target keeps the shards and adds new ones.
    more = data.write_sample_store(str(tmp_path), sum(store.counts) + 1, fc, **kw)
    assert more.counts[: len(store.counts)] == store.counts
    assert len(more.counts) > len(store.counts)
    # Another window setting is another store.
    other = data.write_sample_store(str(tmp_path), 4, fc, **{**kw, "stride": 20})
    assert other.root != store.root


def test_sample_store_samples_equal_the_direct_build(tmp_path):
    from waymax_lite import synthetic

    fc = _tiny_features()
    store = data.write_sample_store(
        str(tmp_path), 5, fc, windows=3, stride=10, scenes_per_shard=2, progress=False
    )
    flats = []
    for i in range(data.HOLDOUT_SIZE, data.HOLDOUT_SIZE + 2):
        flats += [
            f
            for f, _ in synthetic.generate_windows(
                data.TRAIN_SPLIT, i, synthetic.SyntheticConfig(), 3, 10
            )
        ]
    direct = data.SampleBuilder(fc)([synthetic.state_from_flat(f) for f in flats])
    n = min(len(flats), len(store))
    got = store.take(np.arange(n)[::-1])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(direct), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:n][::-1])
    # Windows of one episode are distinct samples (another current state).
    av = np.asarray(direct.targets.av_future[:, 10, :2])
    assert len({tuple(np.round(r, 3)) for r in av}) == len(av)
    with pytest.raises(data.DataError, match="out of range"):
        store.take(np.array([len(store)]))


@pytest.mark.slow
def test_two_writer_processes_give_the_same_store(tmp_path):
    fc = _tiny_features()
    kw = dict(windows=2, stride=10, scenes_per_shard=1, progress=False)
    one = data.write_sample_store(str(tmp_path / "a"), 6, fc, num_workers=1, **kw)
    two = data.write_sample_store(str(tmp_path / "b"), 6, fc, num_workers=2, **kw)
    assert one.counts == two.counts
    idx = np.arange(len(one))
    for a, b in zip(
        jax.tree.leaves(one.take(idx)), jax.tree.leaves(two.take(idx)), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_training_never_reads_the_held_out_splits():
    for split in ("synthetic-val", "synthetic-test", "synthetic-dev"):
        with pytest.raises(data.DataError, match="never"):
            data.generate_states([0], split=split)


def test_the_store_key_hashes_the_generator_and_feature_code():
    from carplan_jax.data import store

    paths = store.fingerprint_paths()
    names = {(p.parent.name, p.name) for p in paths}
    # Every pattern matches files (a moved module would silently drop out).
    assert ("features", "build.py") in names
    assert ("features", "reference_lines.py") in names
    assert ("synthetic", "scenario.py") in names and (
        "synthetic",
        "traffic.py",
    ) in names
    for pattern in store.FINGERPRINT_FILES:
        folder = pattern.split("/")[-2]
        assert any(p.parent.name == folder for p in paths), pattern
    assert len(store.code_fingerprint()) == 16


def test_the_pipeline_error_is_a_reader_error_and_survives_pickling():
    import pickle

    from waymax_lite import io

    err = pickle.loads(pickle.dumps(data.DataError("broken shard 3")))
    assert type(err) is data.DataError and isinstance(err, io.DataError)
    assert str(err) == "broken shard 3"
    located = pickle.loads(pickle.dumps(data.DataError("bad", "s.npz", 1, "x")))
    assert type(located) is data.DataError
    assert str(located) == "s.npz: record 1: field 'x': bad"
