"""TFRecord framing: CRC32C, masked CRCs, round trip, and clear errors on damaged files."""
import struct

import pytest

from ogmbench.data.formats import tfrecord as tfr


def test_crc32c_check_value():
    assert tfr.crc32c(b"123456789") == 0xE3069283
    assert tfr._crc32c_python(b"123456789") == 0xE3069283
    for data in (b"", b"\x00" * 33, bytes(range(256)) * 3):
        assert tfr._crc32c_python(data) == tfr.crc32c(data)


def test_masked_crc_formula():
    c = tfr.crc32c(b"abc")
    assert tfr.masked_crc32c(b"abc") == ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_round_trip_and_layout(tmp_path):
    path = tmp_path / "a.tfrecord"
    recs = [b"", b"x", b"hello world" * 100]
    assert tfr.write_records(path, recs) == 3
    assert tfr.read_records(path) == recs
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    assert n == 0 and len(raw) == sum(16 + len(r) for r in recs)


def _damage(path, pos):
    raw = bytearray(path.read_bytes())
    raw[pos] ^= 0x01
    path.write_bytes(bytes(raw))


def test_data_crc_mismatch_names_file_and_offset(tmp_path):
    path = tmp_path / "b.tfrecord"
    tfr.write_records(path, [b"first", b"second"])
    second = 16 + 5
    _damage(path, second + 12 + 2)   # a byte inside the second record's data
    it = tfr.iter_records(path)
    assert next(it) == b"first"
    with pytest.raises(tfr.TFRecordError, match=rf"b\.tfrecord: data CRC mismatch .*offset {second}"):
        next(it)


def test_length_crc_mismatch_and_truncation(tmp_path):
    path = tmp_path / "c.tfrecord"
    tfr.write_records(path, [b"payload"])
    _damage(path, 9)                 # the length CRC
    with pytest.raises(tfr.TFRecordError, match="length CRC mismatch in record at byte offset 0"):
        tfr.read_records(path)
    tfr.write_records(path, [b"payload"])
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(tfr.TFRecordError, match="truncated record at byte offset 0"):
        tfr.read_records(path)
