"""The streaming input (`carplan_jax.data.stream`): order, resume, hosts, real WOMD."""

from __future__ import annotations

import collections
import dataclasses
import itertools
import os
import pathlib

import jax
import numpy as np
import pytest

from carplan_jax import config as _config
from carplan_jax import data
from carplan_jax.data import stream
from waymax_lite import io


def _spec(n_files=5, **kw):
    return stream.StreamSpec(tuple(f"f{i}" for i in range(n_files)), "womd", **kw)


def _all_refs(sizes, first, files):
    return sorted((int(f), r) for f in files for r in range(first[f], sizes[f]))


# ----------------------------------------------------------------------------
# TFRecord random access.


def test_record_offsets_and_random_access_match_the_sequential_reader(tmp_path):
    payloads = [b"", b"a", b"x" * 1000, bytes(range(256))]
    path = tmp_path / "r.tfrecord"
    io.write_tfrecord(path, payloads)
    offsets = io.record_offsets(path)
    assert offsets[0] == 0 and len(offsets) == len(payloads)
    # header 12 + payload + footer 4
    assert np.diff(offsets).tolist() == [16 + len(p) for p in payloads[:-1]]
    for i in reversed(range(len(payloads))):  # any order
        assert io.read_record_at(path, offsets[i], i) == payloads[i]
    assert list(io.read_tfrecord(path)) == payloads


def test_record_offsets_name_the_truncated_and_the_corrupt_record(tmp_path):
    path = tmp_path / "r.tfrecord"
    io.write_tfrecord(path, [b"abc", b"defgh"])
    raw = path.read_bytes()
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(raw[:-3])
    with pytest.raises(io.DataError, match=r"cut.tfrecord.*record 1.*'data'"):
        io.record_offsets(cut)
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(raw[:19] + bytes([raw[19] ^ 0xFF]) + raw[20:])  # 2nd length
    with pytest.raises(io.DataError, match=r"record 1.*'length_crc'"):
        io.record_offsets(bad)
    payload = tmp_path / "payload.tfrecord"
    payload.write_bytes(raw[:13] + bytes([raw[13] ^ 0xFF]) + raw[14:])
    assert io.record_offsets(payload) == [0, 19]  # headers are fine ...
    with pytest.raises(io.DataError, match=r"record 0.*'data_crc'"):
        io.read_record_at(payload, 0, 0)  # ... the payload is not


# ----------------------------------------------------------------------------
# The order: files per epoch and process, the shuffle buffer, resume.


@pytest.mark.parametrize("processes", [1, 2, 3])
def test_each_epoch_splits_the_files_disjointly_over_processes(processes):
    for epoch in range(3):
        parts = [
            stream.epoch_files(7, 0, epoch, p, processes).tolist()
            for p in range(processes)
        ]
        flat = sorted(itertools.chain(*parts))
        assert flat == list(range(7))
    a = stream.epoch_files(7, 0, 0).tolist()
    assert a != stream.epoch_files(7, 0, 1).tolist()  # a new file order per epoch
    assert a == stream.epoch_files(7, 0, 0).tolist()  # pure in (seed, epoch)
    assert stream.epoch_files(7, 0, 0, shuffle=False).tolist() == list(range(7))


@pytest.mark.parametrize("buffer", [0, 1, 4, 64])
@pytest.mark.parametrize("skip", [0, 5])
def test_an_epoch_is_a_permutation_of_the_process_records(buffer, skip):
    sizes = [3, 0, 4, 2, 6]
    first = stream._first_records(sizes, skip)
    spec = _spec(buffer=buffer, skip=skip, seed=3)
    for p in range(2):
        refs = list(stream.epoch_refs(sizes, first, spec, 1, p, 2))
        files = stream.epoch_files(5, 3, 1, p, 2)
        assert sorted(refs) == _all_refs(sizes, first, files)
        assert len(set(refs)) == len(refs)
    refs = list(stream.epoch_refs(sizes, first, spec, 0))
    assert all(r >= first[f] for f, r in refs)  # held-out records never appear
    files = stream.epoch_files(5, 3, 0)
    sequential = [(int(f), r) for f in files for r in range(first[f], sizes[f])]
    assert (refs == sequential) == (buffer <= 1)


def test_the_buffer_shuffles_across_files_but_stays_local():
    sizes = [50] * 4
    spec = _spec(4, buffer=8, seed=1, shuffle=True)
    refs = list(stream.epoch_refs(sizes, [0] * 4, spec, 0))
    files = stream.epoch_files(4, 1, 0).tolist()
    rank = {ref: i for i, ref in enumerate((f, r) for f in files for r in range(50))}
    delay = np.array([i - rank[ref] for i, ref in enumerate(refs)])
    assert (delay != 0).mean() > 0.8
    # A record leaves the buffer at most ~`buffer` places early; late ones
    # linger geometrically (mean `buffer`), so the window is local on average.
    assert delay.min() >= -8 and np.median(np.abs(delay)) < 16
    other = list(stream.epoch_refs(sizes, [0] * 4, _spec(4, buffer=8, seed=2), 0))
    assert other != refs


@pytest.mark.parametrize("start", [0, 1, 9, 14, 15, 31, 47])
@pytest.mark.parametrize("process", [0, 1])
def test_a_resumed_stream_equals_the_uninterrupted_one(start, process):
    sizes = [4, 3, 5, 0, 3]  # 15 records, epochs of unequal length per process
    spec = _spec(buffer=4, seed=7)
    whole = list(itertools.islice(stream.stream_refs(sizes, spec, 0, process, 2), 80))
    resumed = list(
        itertools.islice(stream.stream_refs(sizes, spec, start, process, 2), 20)
    )
    assert resumed == whole[start : start + 20]


def test_stream_refs_refuses_impossible_layouts():
    with pytest.raises(ValueError, match="3 processes but only 2 files"):
        next(stream.stream_refs([2, 2], _spec(2), 0, 0, 3))
    with pytest.raises(ValueError, match="no training records"):
        next(stream.stream_refs([2, 1], _spec(2, skip=3)))
    unshuffled = _spec(2, shuffle=False)
    with pytest.raises(ValueError, match="process 1 of 2 gets no records"):
        next(stream.stream_refs([3, 0], unshuffled, 0, 1, 2))
    assert len(list(itertools.islice(stream.stream_refs([3, 0], unshuffled), 7))) == 7


# ----------------------------------------------------------------------------
# Batches from files: real WOMD records and our own shards.


def _womd_glob(tmp_path, example_path, scenario_path, files=3, per_file=2):
    """Files of real WOMD records (tf.Example and Scenario, alternating)."""
    records = [
        next(io.read_tfrecord(example_path)),
        next(io.read_tfrecord(scenario_path)),
    ]
    for k in range(files):
        io.write_tfrecord(
            tmp_path / f"train.tfrecord-{k:05d}",
            [records[(k + i) % 2] for i in range(per_file)],
        )
    return str(tmp_path / "train.tfrecord-*")


def _assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_womd_stream_resumes_exactly_and_reads_real_records(
    tmp_path, womd_example_path, womd_scenario_path
):
    fc = _config.load_config("tiny").features
    pattern = _womd_glob(tmp_path, womd_example_path, womd_scenario_path)
    spec = stream.StreamSpec(tuple(data.expand_paths(pattern)), "womd", buffer=3)
    kw = {"cache_dir": str(tmp_path / "cache")}
    whole = list(itertools.islice(stream.stream_batches(spec, fc, 2, 0, **kw), 4))
    assert whole[0].features.agent_pos.shape == (2, fc.num_agents, fc.num_history, 2)
    assert all(b.features.ref_valid.any() for b in whole)
    # Steps 2 and 3 cross an epoch (6 records, batches of 2: 3 per epoch).
    resumed = list(itertools.islice(stream.stream_batches(spec, fc, 2, 2, **kw), 2))
    for a, b in zip(whole[2:], resumed, strict=True):
        _assert_same(a, b)
    # The two real scenarios differ, and both appear.
    seen = {b.features.agent_pos[i].tobytes() for b in whole for i in range(2)}
    assert len(seen) == 2
    assert list((tmp_path / "cache").glob("stream-index-*.json"))


def test_worker_processes_give_the_same_batches(
    tmp_path, womd_example_path, womd_scenario_path
):
    fc = _config.load_config("tiny").features
    pattern = _womd_glob(tmp_path, womd_example_path, womd_scenario_path, 2, 2)
    spec = stream.StreamSpec(tuple(data.expand_paths(pattern)), "womd", buffer=2)
    inline = list(itertools.islice(stream.stream_batches(spec, fc, 2, 1), 2))
    pooled = stream.stream_batches(spec, fc, 2, 1, num_workers=2, ahead=2)
    got = list(itertools.islice(pooled, 2))
    pooled.close()  # shuts the pool down
    for a, b in zip(inline, got, strict=True):
        _assert_same(a, b)


def test_a_corrupt_file_in_the_glob_is_named_before_training(
    tmp_path, womd_example_path, womd_scenario_path
):
    pattern = _womd_glob(tmp_path, womd_example_path, womd_scenario_path)
    victim = tmp_path / "train.tfrecord-00001"
    victim.write_bytes(victim.read_bytes()[:-10])
    spec = stream.StreamSpec(tuple(data.expand_paths(pattern)), "womd")
    with pytest.raises(io.DataError, match=r"train.tfrecord-00001.*record 1"):
        stream.file_sizes(spec, cache_dir=None)


def test_shard_stream_through_make_run_data_holds_out_and_splits_hosts(tmp_path):
    from carplan_jax.training import loop as train

    fc = _config.load_config("tiny").features
    states = data.generate_states([data.HOLDOUT_SIZE + i for i in range(6)])
    assert len(states) == 6
    for k in range(3):
        io.write_shard(tmp_path / f"s{k}.npz", states[2 * k : 2 * k + 2])
    tc = train.TrainConfig(
        data_source="shards",
        data_path=str(tmp_path / "s*.npz"),
        stream=True,
        shuffle_buffer=2,
        batch_size=2,
        eval_size=1,
        eval_batch_size=1,
    )
    kw = {"cache_dir": str(tmp_path / "cache")}
    rd = data.make_run_data(tc, fc, process_index=0, process_count=1, **kw)
    assert rd.num_train is None  # a stream has no table
    two_epochs = list(itertools.islice(rd.train_batches(0), 5))  # 10 = 2 x 5 records
    ((ev, _),) = rd.eval_batches()
    seen = collections.Counter(
        b.features.agent_pos[i].tobytes() for b in two_epochs for i in range(2)
    )
    assert ev.features.agent_pos[0].tobytes() not in seen  # scene 0 is held out
    assert sorted(seen.values()) == [2] * 5  # the other five, once per epoch
    # Through the feature cache: the same samples in the same order.
    tcc = dataclasses.replace(tc, feature_cache=True)
    rdc = data.make_run_data(tcc, fc, process_index=0, process_count=1, **kw)
    for a, b in zip(two_epochs, itertools.islice(rdc.train_batches(0), 5), strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    assert list((tmp_path / "cache").glob("stream-samples-*/shard-00002/meta.json"))
    # Two hosts: one sample each per step, from disjoint files.
    halves = [
        data.make_run_data(tc, fc, process_index=p, process_count=2, **kw)
        for p in range(2)
    ]
    b = [next(h.train_batches(0)) for h in halves]
    assert b[0].features.agent_pos.shape[0] == 1
    files = [stream.epoch_files(3, 0, 0, p, 2).tolist() for p in range(2)]
    assert not set(files[0]) & set(files[1])
    assert not np.array_equal(b[0].features.agent_pos, b[1].features.agent_pos)


def test_stream_needs_a_file_source():
    from carplan_jax.training import loop as train

    with pytest.raises(ValueError, match="stream needs data_source"):
        train.TrainConfig(stream=True)


def test_the_feature_cache_gives_the_streamed_samples_and_is_built_once(
    tmp_path, monkeypatch, womd_example_path, womd_scenario_path
):
    fc = _config.load_config("tiny").features
    pattern = _womd_glob(tmp_path, womd_example_path, womd_scenario_path, 3, 2)
    spec = stream.StreamSpec(tuple(data.expand_paths(pattern)), "womd", buffer=3)
    cache = str(tmp_path / "cache")
    store = stream.feature_cache(spec, fc, cache_dir=cache)
    assert len(store) == 6 and store.counts == [2, 2, 2]
    direct = list(itertools.islice(stream.stream_batches(spec, fc, 2, 1), 4))
    cached = stream.stream_batches(spec, fc, 2, 1, store=store, cache_dir=cache)
    for a, b in zip(direct, itertools.islice(cached, 4), strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    # A second run finds every shard: nothing is decoded again ...
    monkeypatch.setattr(stream, "_cache_job", lambda job: pytest.fail("rebuilt"))
    again = stream.feature_cache(spec, fc, cache_dir=cache)
    assert again.root == store.root
    # ... until a file changes (another key, another store).
    victim = pathlib.Path(spec.paths[0])
    victim.write_bytes(victim.read_bytes())
    os.utime(victim, ns=(1, 1))
    with pytest.raises(pytest.fail.Exception, match="rebuilt"):
        stream.feature_cache(spec, fc, cache_dir=cache)
