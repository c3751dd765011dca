"""TFRecord files without TensorFlow: a reader that checks every CRC and a writer.

Framing of one record (as TensorFlow writes it):

    uint64  length           little endian
    uint32  masked_crc32c(length bytes)
    bytes   data[length]
    uint32  masked_crc32c(data)

with ``masked(c) = ((c >> 15 | c << 17) mod 2^32 + 0xA282EAD8) mod 2^32``. CRC32C is the
Castagnoli polynomial; ``google_crc32c`` computes it in C when present, otherwise a table-driven
pure-Python fallback is used (slow, but correct: CRC32C(b"123456789") == 0xE3069283).

API::

    for data in iter_records(path):          # bytes of each record, CRCs checked
        frame = dataset_pb2.Frame.FromString(data)

    with TFRecordWriter(path) as w:
        w.write(frame.SerializeToString())
"""
from __future__ import annotations

import os
import struct
from typing import BinaryIO, Iterator

from ogmbench.errors import OgmbenchError

__all__ = ["TFRecordError", "crc32c", "masked_crc32c", "read_record_at", "iter_records",
           "read_records", "TFRecordWriter", "write_records"]

_MASK_DELTA = 0xA282EAD8


class TFRecordError(OgmbenchError, ValueError):
    """A TFRecord file is truncated or a CRC does not match. The message is
    ``"<path>: <reason>"``; ``reason`` names the byte offset of the bad record, ``next_offset``
    is where the following record starts (None: the framing is lost from here on)."""

    def __init__(self, path: str, reason: str, next_offset: int | None = None):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason, self.next_offset = path, reason, next_offset

    def __reduce__(self):  # keep the fields across processes
        return (type(self), (self.path, self.reason, self.next_offset))


def _make_table() -> list[int]:
    poly = 0x82F63B78  # CRC32C (Castagnoli), reflected
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return table


try:  # the C implementation; the fallback below gives the same numbers, only slower
    import google_crc32c as _gcrc

    def crc32c(data: bytes) -> int:
        """CRC32C (Castagnoli) of ``data`` as an unsigned 32-bit int."""
        return int(_gcrc.value(bytes(data)))
except ImportError:  # pragma: no cover - exercised only where google_crc32c is absent
    _TABLE = _make_table()

    def crc32c(data: bytes) -> int:
        """CRC32C (Castagnoli) of ``data`` as an unsigned 32-bit int (pure Python)."""
        c = 0xFFFFFFFF
        for b in bytes(data):
            c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
        return c ^ 0xFFFFFFFF


def _crc32c_python(data: bytes) -> int:
    """Pure-Python CRC32C, kept importable so tests can check it against the C one."""
    table = _make_table()
    c = 0xFFFFFFFF
    for b in bytes(data):
        c = table[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """The masked CRC32C TFRecord stores (see module docstring)."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def read_record_at(f: BinaryIO, path: str, offset: int, check_crc: bool = True) -> bytes | None:
    """Data of the record that starts at byte ``offset`` of the open file ``f``; None at the
    clean end of the file. The one function that reads TFRecord framing: :func:`iter_records`
    walks a file with it, the Waymo source reads single records at indexed offsets with it.

    :raises TFRecordError: a truncated record or a CRC mismatch; its ``reason`` names the byte
        offset, its ``next_offset`` is where the next record starts, or None when the framing is
        lost (a short or corrupt length field: no later record can be found).
    """
    f.seek(offset)
    header = f.read(8)
    if not header:
        return None
    if len(header) != 8:
        raise TFRecordError(path, f"truncated record at byte offset {offset}: "
                                  f"expected 8 length bytes, got {len(header)}")
    (length,) = struct.unpack("<Q", header)
    length_crc = f.read(4)
    if len(length_crc) != 4:
        raise TFRecordError(path, f"truncated record at byte offset {offset}: "
                                  f"expected 4 bytes of length CRC, got {len(length_crc)}")
    if check_crc and masked_crc32c(header) != struct.unpack("<I", length_crc)[0]:
        raise TFRecordError(path, f"length CRC mismatch in record at byte offset {offset}")
    data = f.read(length)
    data_crc = f.read(4)
    if len(data) != length or len(data_crc) != 4:
        raise TFRecordError(path, f"truncated record at byte offset {offset}: "
                                  f"expected {length} bytes of data and 4 of data CRC, "
                                  f"got {len(data) + len(data_crc)}")
    if check_crc and masked_crc32c(data) != struct.unpack("<I", data_crc)[0]:
        raise TFRecordError(path, f"data CRC mismatch in record at byte offset {offset}",
                            next_offset=offset + 16 + length)
    return data


def iter_records(path: str | os.PathLike, check_crc: bool = True) -> Iterator[bytes]:
    """Yield the data of every record in a TFRecord file, in order.

    :param path: the file (uncompressed TFRecord, as the Waymo Open Dataset ships).
    :param check_crc: verify the length and data CRCs (default; turn off only to salvage data).
    :raises TFRecordError: on a truncated record or a CRC mismatch, naming the file and the byte
        offset where the bad record starts.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        offset = 0
        while (data := read_record_at(f, path, offset, check_crc)) is not None:
            yield data
            offset += 16 + len(data)


def read_records(path: str | os.PathLike, check_crc: bool = True) -> list[bytes]:
    """All records of a file as a list (see :func:`iter_records`)."""
    return list(iter_records(path, check_crc=check_crc))


def encode_record(data: bytes) -> bytes:
    """The framed bytes of one record."""
    data = bytes(data)
    header = struct.pack("<Q", len(data))
    return (header + struct.pack("<I", masked_crc32c(header)) + data
            + struct.pack("<I", masked_crc32c(data)))


class TFRecordWriter:
    """Append records to a new TFRecord file. Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._f = open(self.path, "wb")
        self.records = 0

    def write(self, data: bytes) -> None:
        """Write one record (``data`` is the serialized payload, e.g. a proto's bytes)."""
        self._f.write(encode_record(data))
        self.records += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "TFRecordWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_records(path: str | os.PathLike, records) -> int:
    """Write an iterable of bytes as a TFRecord file; returns the number of records."""
    with TFRecordWriter(path) as w:
        for r in records:
            w.write(r)
        return w.records
