"""Dataset shards: bit-identical round trip of real scenes, damage detection."""

from __future__ import annotations

import zipfile

import jax
import numpy as np
import pytest

from waymax_lite import datatypes as dt
from waymax_lite import io
from waymax_lite.config import DatasetConfig


@pytest.fixture(scope="module")
def states(womd_example_path, womd_scenario_path):
    return list(io.load_womd([womd_example_path, womd_scenario_path]))


@pytest.fixture(scope="module")
def shard(states, tmp_path_factory):
    path = tmp_path_factory.mktemp("shards") / "s-00000.npz"
    extra = {"feature": np.arange(2 * 3, dtype=np.float16).reshape(2, 3)}
    io.write_shard(path, states, extra=extra)
    return path


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(tree)[0]


def test_round_trip_bit_identical(states, shard):
    got, extra = io.read_shard(shard)
    got.validate()
    assert got.shape == (2,)
    want = jax.tree.map(lambda *xs: np.stack(xs), *states)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for (kp, a), (_, b) in zip(_leaves(got), _leaves(want), strict=True):
        assert isinstance(a, np.ndarray), kp
        assert a.dtype == b.dtype and a.shape == b.shape, kp
        assert a.tobytes() == b.tobytes(), kp
    assert extra["feature"].dtype == np.float16
    np.testing.assert_array_equal(extra["feature"], np.arange(6).reshape(2, 3))
    assert dt.decode_scenario_id(got.scenario_id[1]) == "637f20cafde22ff8"


def test_batched_and_single_inputs(states, tmp_path):
    batched = jax.tree.map(lambda *xs: np.stack(xs), *states)
    io.write_shard(tmp_path / "b.npz", batched)
    again, extra = io.read_shard(tmp_path / "b.npz")
    assert extra == {}
    for (_, a), (_, b) in zip(_leaves(again), _leaves(batched), strict=True):
        assert a.tobytes() == b.tobytes()
    io.write_shard(tmp_path / "one.npz", states[0])
    one, _ = io.read_shard(tmp_path / "one.npz")
    assert one.shape == (1,)


def test_compact(shard, states):
    raw_bytes = sum(leaf.nbytes for s in states for leaf in jax.tree.leaves(s))
    assert shard.stat().st_size < raw_bytes / 4


def test_bad_inputs(states, tmp_path, womd_example_path):
    with pytest.raises(ValueError, match="extra 'x'"):
        io.write_shard(tmp_path / "x.npz", states, extra={"x": np.zeros(3)})
    with pytest.warns(io.TruncationWarning):
        small = next(io.load_womd(womd_example_path, DatasetConfig(max_num_objects=8)))
    with pytest.raises(ValueError, match="states differ in shape"):
        io.write_shard(tmp_path / "y.npz", [states[0], small])
    assert not list(tmp_path.glob("y.npz*"))


def test_truncated_shard(shard, tmp_path):
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(io.DataError) as e:
        io.read_shard(bad)
    assert str(bad) in str(e.value)


def test_damaged_array_is_named(shard, tmp_path):
    bad = tmp_path / "damaged.npz"
    with zipfile.ZipFile(shard) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "log_trajectory/x.npy":
                data = bytearray(data)
                data[-5] ^= 0x10  # one bit of one float
                data = bytes(data)
            zout.writestr(item, data)
    with pytest.raises(io.DataError) as e:
        io.read_shard(bad)
    msg = str(e.value)
    assert str(bad) in msg and "'log_trajectory/x'" in msg and "checksum" in msg


def test_flipped_compressed_byte(shard, tmp_path):
    raw = bytearray(shard.read_bytes())
    with zipfile.ZipFile(shard) as z:
        info = z.getinfo("roadgraph_points/x.npy")
    # Inside that member's compressed data (after its local header).
    raw[info.header_offset + 30 + len(info.filename) + 40] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(io.DataError) as e:
        io.read_shard(bad)
    msg = str(e.value)
    assert str(bad) in msg and "roadgraph_points/x" in msg


def test_missing_array(shard, tmp_path):
    bad = tmp_path / "missing.npz"
    with zipfile.ZipFile(shard) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            if item.filename != "object_metadata/is_sdc.npy":
                zout.writestr(item, zin.read(item.filename))
    with pytest.raises(io.DataError, match="object_metadata/is_sdc"):
        io.read_shard(bad)
    with pytest.raises(io.DataError, match="no such file"):
        io.read_shard(tmp_path / "absent.npz")


def test_shard_size_reads_the_metadata_only(states, shard, tmp_path):
    assert io.shard_size(shard) == len(states)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(io.DataError, match="bad.npz"):
        io.shard_size(bad)
