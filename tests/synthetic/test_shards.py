"""Writing generated splits as shards and reading them back."""

import os

import jax
import numpy as np
import pytest

from waymax_lite import synthetic as S
from waymax_lite.io import shards
from waymax_lite.io.errors import DataError
from waymax_lite.synthetic import report


def test_write_split_reads_back_bit_identically(tmp_path):
    files = report.write_split(str(tmp_path), "synthetic-val", [3, 4, 5], shard_size=2)
    assert [os.path.basename(f) for f in files] == [
        "synthetic-val-00000.npz",
        "synthetic-val-00001.npz",
    ]
    state, extra = shards.read_shard(files[0])
    assert state.shape == (2,)
    np.testing.assert_array_equal(extra["index"], [3, 4])
    ref, infos = S.generate_batch("synthetic-val", [3, 4])
    assert jax.tree.structure(state) == jax.tree.structure(ref)
    leaves = jax.tree.leaves(state)
    assert len(leaves) > 10
    for a, b in zip(leaves, jax.tree.leaves(ref), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    np.testing.assert_array_equal(extra["intention"], [i.intention for i in infos])


def test_damaged_shard_raises(tmp_path):
    (f,) = report.write_split(str(tmp_path), "synthetic-val", [0], shard_size=4)
    raw = bytearray(open(f, "rb").read())
    mid = len(raw) // 2
    raw[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(DataError):
        shards.read_shard(bad)
