"""Telemetry logs (.tlog) as MAVProxy and ground stations write them.

A .tlog is a sequence of records, each an 8-byte big-endian timestamp (microseconds since
the UNIX epoch) followed by one raw MAVLink frame. pymavlink's ``mavutil.mavlink_connection``
reads it back (``mavlogfile``), as do MAVExplorer and QGroundControl. Both directions of a link
are logged; the file is flushed regularly so a stop at any moment leaves whole records.
Records are packed and written in batches, so logging a message costs a loop little.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import Any

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames with timestamps to a .tlog file."""

    def __init__(self, path: Path, flush_every: int = 100) -> None:
        self.path = path
        self._fh = path.open("wb")
        self._flush_every = flush_every
        self._pending: list[tuple[int, bytes]] = []  # ([us] stamp, frame), not yet written
        self.records = 0

    def write(self, frame: bytes | bytearray, stamp_s: float | None = None) -> None:
        """Log one raw frame (``msg.get_msgbuf()``) at ``stamp_s`` (default: now) [s]."""
        if self._fh.closed:
            return
        stamp = time.time() if stamp_s is None else stamp_s
        self._pending.append((int(stamp * 1e6), bytes(frame)))
        self.records += 1
        if len(self._pending) >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Write what is pending and flush the file."""
        if self._fh.closed:
            return
        self._fh.write(b"".join(_STAMP.pack(stamp) + frame for stamp, frame in self._pending))
        self._pending.clear()
        self._fh.flush()

    def write_message(self, msg: Any) -> None:
        """Log a message that was packed or parsed (its buffer is its frame)."""
        buf = msg.get_msgbuf()
        if buf:
            self.write(buf)

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if not self._fh.closed:
            self.flush()
            self._fh.close()
