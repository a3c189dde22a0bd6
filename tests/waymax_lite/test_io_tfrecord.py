"""TFRecord framing: round trip, CRC checks, truncation, multi-file streaming."""

from __future__ import annotations

import struct

import pytest

from waymax_lite import io


def _records(n, start=0):
    return [f"record-{i}".encode() * (i + 1) for i in range(start, start + n)]


def test_masked_crc_known_values():
    # crc32c(b"") == 0, so the masked value is the mask delta alone.
    assert io.masked_crc32c(b"") == 0xA282EAD8
    # crc32c(b"123456789") == 0xE3069283 (the standard check value).
    c = 0xE3069283
    want = ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF
    assert io.masked_crc32c(b"123456789") == want


def test_round_trip_and_framing(tmp_path):
    path = tmp_path / "a.tfrecord"
    recs = [b"", *_records(3)]
    assert io.write_tfrecord(path, recs) == 4
    assert list(io.read_tfrecord(path)) == recs
    raw = path.read_bytes()
    assert len(raw) == sum(16 + len(r) for r in recs)
    assert struct.unpack("<Q", raw[:8])[0] == 0


def test_real_files_pass_crc(womd_example_path, womd_scenario_path):
    for p in (womd_example_path, womd_scenario_path):
        recs = list(io.read_tfrecord(p))
        assert len(recs) == 1 and len(recs[0]) > 900_000


@pytest.mark.parametrize(
    "cut, field",
    [(-3, "data_crc"), (-10, "data"), (16 + 5 + 4, "length")],
)
def test_truncated_file(tmp_path, cut, field):
    path = tmp_path / "t.tfrecord"
    io.write_tfrecord(path, _records(2))
    raw = path.read_bytes()
    path.write_bytes(raw[:cut])
    it = io.read_tfrecord(path)
    assert next(it) == _records(1)[0]  # the first record is intact
    with pytest.raises(io.DataError) as e:
        next(it)
    msg = str(e.value)
    assert str(path) in msg and "record 1" in msg and field in msg
    assert "truncated" in msg
    assert e.value.record == 1 and e.value.field == field


def test_flipped_byte_is_a_crc_error(tmp_path):
    path = tmp_path / "f.tfrecord"
    io.write_tfrecord(path, _records(2))
    raw = bytearray(path.read_bytes())
    first = 16 + len(_records(1)[0])
    raw[first + 12 + 3] ^= 0x01  # a byte of record 1's payload
    path.write_bytes(bytes(raw))
    with pytest.raises(io.DataError, match=r"record 1: field 'data_crc'") as e:
        list(io.read_tfrecord(path))
    assert str(path) in str(e.value)
    # Without the check the (damaged) payload is returned.
    got = list(io.read_tfrecord(path, check_crc=False))
    assert got[0] == _records(1)[0] and got[1] != _records(2)[1]


def test_flipped_length_byte(tmp_path):
    path = tmp_path / "l.tfrecord"
    io.write_tfrecord(path, _records(1))
    raw = bytearray(path.read_bytes())
    raw[0] ^= 0x04
    path.write_bytes(bytes(raw))
    with pytest.raises(io.DataError, match=r"record 0: field 'length_crc'"):
        list(io.read_tfrecord(path))


def test_glob_streaming_sorted_and_lazy(tmp_path):
    for i, name in enumerate(["s-00002", "s-00000", "s-00001"]):
        io.write_tfrecord(tmp_path / name, _records(2, start=10 * i))
    # A damaged last file: records before it still stream out first.
    (tmp_path / "s-00003").write_bytes(b"\x01\x02")
    it = io.iter_records(str(tmp_path / "s-*"))
    got = [next(it) for _ in range(6)]
    names = [p.rsplit("/", 1)[1] for p, _, _ in got]
    assert names == ["s-00000"] * 2 + ["s-00001"] * 2 + ["s-00002"] * 2
    assert [i for _, i, _ in got] == [0, 1] * 3
    assert got[0][2] == _records(1, start=10)[0]
    with pytest.raises(io.DataError, match="s-00003: record 0"):
        next(it)
    # A list of paths, duplicates removed, sorted.
    files = io.expand_paths([tmp_path / "s-00001", str(tmp_path / "s-0000[01]")])
    assert [f.rsplit("/", 1)[1] for f in files] == ["s-00000", "s-00001"]


def test_missing_paths(tmp_path):
    with pytest.raises(io.DataError, match="matches no file"):
        io.expand_paths(str(tmp_path / "none-*"))
    with pytest.raises(io.DataError, match="no such file"):
        io.expand_paths(tmp_path / "absent.tfrecord")


def test_data_error_fields_and_pickle():
    import pickle

    e = io.DataError("bad", "f.tfrecord", 2, "state/x")
    assert str(e) == "f.tfrecord: record 2: field 'state/x': bad"
    again = pickle.loads(pickle.dumps(e))
    assert str(again) == str(e) and again.field == "state/x" and again.record == 2
    assert isinstance(e, ValueError)
