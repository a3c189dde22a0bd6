"""TFRecord framing: reading (lazily, over many files) and writing, without TF.

A TFRecord file is a sequence of records, each framed as::

    uint64 length (little endian) | uint32 masked_crc32c(length bytes)
    | length bytes of data        | uint32 masked_crc32c(data)

with ``masked(c) = ((c >> 15) | (c << 17)) + 0xA282EAD8  (mod 2**32)``.
"""

from __future__ import annotations

import glob as _glob
import os
import struct
from collections.abc import Iterable, Iterator

import crc32c as _crc32c

from waymax_lite.io.errors import DataError

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")

PathLike = str | os.PathLike


def masked_crc32c(data: bytes) -> int:
    """The TFRecord masked CRC32C of `data`."""
    crc = _crc32c.crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def _read_length(f, path: str, index: int | None, check_crc: bool) -> int | None:
    """Reads a record header at `f`'s position: its payload length (None at EOF)."""
    header = f.read(_HEADER.size)
    if not header:
        return None
    if len(header) < _HEADER.size:
        raise DataError(
            f"truncated file: {len(header)} of {_HEADER.size} header bytes",
            path,
            index,
            "length",
        )
    length, length_crc = _HEADER.unpack(header)
    if check_crc and masked_crc32c(header[:8]) != length_crc:
        raise DataError(
            "length checksum mismatch (corrupt file)", path, index, "length_crc"
        )
    return length


def _read_record(f, size: int, path: str, index: int, check_crc: bool) -> bytes | None:
    """Reads the record at `f`'s position (None at a clean end of file)."""
    length = _read_length(f, path, index, check_crc)
    if length is None:
        return None
    # Bounded by what is left of the file: with check_crc=False a corrupt
    # length must give a DataError, not a huge allocation.
    left = size - f.tell()
    data = f.read(min(length, left))
    if len(data) < length:
        raise DataError(
            f"truncated file or corrupt length field: {len(data)} of "
            f"{length} data bytes left in the file",
            path,
            index,
            "data",
        )
    footer = f.read(_FOOTER.size)
    if len(footer) < _FOOTER.size:
        raise DataError(
            "truncated file: missing data checksum", path, index, "data_crc"
        )
    if check_crc and masked_crc32c(data) != _FOOTER.unpack(footer)[0]:
        raise DataError(
            "data checksum mismatch (corrupt file)", path, index, "data_crc"
        )
    return data


def read_tfrecord(path: PathLike, check_crc: bool = True) -> Iterator[bytes]:
    """Yields the payload of every record of one TFRecord file, lazily.

    Args:
      path: the file.
      check_crc: verify both checksums of every record.

    Raises:
      DataError: truncated file or checksum mismatch (message names the file, the
        record index and the framing field: 'length', 'length_crc', 'data' or
        'data_crc').
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        index = 0
        while (data := _read_record(f, size, path, index, check_crc)) is not None:
            yield data
            index += 1


def record_offsets(path: PathLike, check_crc: bool = True) -> list[int]:
    """The byte offset of every record of one TFRecord file.

    A scan of the record headers only (one seek per record, no payload read), so
    that `read_record_at` can fetch any record later.

    Raises:
      DataError: a truncated file or a corrupt length field (file, record, field).
    """
    path = os.fspath(path)
    offsets: list[int] = []
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        pos = 0
        while pos < size:
            f.seek(pos)
            index = len(offsets)
            length = _read_length(f, path, index, check_crc)
            end = pos + _HEADER.size + length + _FOOTER.size
            if end > size:
                raise DataError(
                    f"truncated file or corrupt length field: record of {length} "
                    f"bytes runs {end - size} bytes past the end of the file",
                    path,
                    index,
                    "data",
                )
            offsets.append(pos)
            pos = end
    return offsets


def read_record_at(
    path: PathLike, offset: int, index: int | None = None, check_crc: bool = True
) -> bytes:
    """The payload of the record that starts at byte `offset` (see `record_offsets`).

    Raises:
      DataError: no record there, truncation or a checksum mismatch; `index`
        (the record's number in the file) is named in the message.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        f.seek(offset)
        data = _read_record(f, size, path, index, check_crc)
    if data is None:
        raise DataError(
            f"no record at byte {offset} (end of file)", path, index, "length"
        )
    return data


def expand_paths(paths_or_glob: PathLike | Iterable[PathLike]) -> list[str]:
    """Resolves a path, a glob pattern or a list of either into a sorted file list.

    Raises:
      DataError: a pattern or path that matches no file.
    """
    if isinstance(paths_or_glob, str | os.PathLike):
        items = [paths_or_glob]
    else:
        items = list(paths_or_glob)
    out: list[str] = []
    for item in items:
        item = os.fspath(item)
        if _glob.has_magic(item):
            matches = sorted(_glob.glob(item))
            if not matches:
                raise DataError("pattern matches no file", item, None, "path")
            out.extend(matches)
        elif os.path.isfile(item):
            out.append(item)
        else:
            raise DataError("no such file", item, None, "path")
    return sorted(dict.fromkeys(out))


def iter_records(
    paths_or_glob: PathLike | Iterable[PathLike], check_crc: bool = True
) -> Iterator[tuple[str, int, bytes]]:
    """Streams `(path, record_index, payload)` over many files (sorted), lazily."""
    for path in expand_paths(paths_or_glob):
        for index, data in enumerate(read_tfrecord(path, check_crc=check_crc)):
            yield path, index, data


def write_tfrecord(path: PathLike, records: Iterable[bytes]) -> int:
    """Writes `records` as a TFRecord file; returns the number written."""
    n = 0
    with open(os.fspath(path), "wb") as f:
        for data in records:
            data = bytes(data)
            length = struct.pack("<Q", len(data))
            f.write(length)
            f.write(_FOOTER.pack(masked_crc32c(length)))
            f.write(data)
            f.write(_FOOTER.pack(masked_crc32c(data)))
            n += 1
    return n
