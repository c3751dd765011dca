"""One record of a Waymo segment file read by byte offset (the low-level reader every loader
shares; it imports nothing else of the Waymo source)."""
from __future__ import annotations

from ogmbench.data.formats.tfrecord import TFRecordError, read_record_at
from ogmbench.data.sources.base import FrameError

__all__ = ["read_frame_bytes"]


def read_frame_bytes(path: str, index: int, offset: int, check_crc: bool) -> bytes:
    """Data of record ``index`` at ``offset``; FrameError naming file, record and offset."""
    try:
        with open(path, "rb") as f:
            data = read_record_at(f, path, offset, check_crc)
    except OSError as e:
        raise FrameError(f"{path}: record {index} (byte offset {offset}): {e}") from e
    except TFRecordError as e:
        raise FrameError(f"{path}: record {index}: {e.reason}") from None
    if data is None:
        raise FrameError(f"{path}: record {index}: no record at byte offset {offset}")
    return data
