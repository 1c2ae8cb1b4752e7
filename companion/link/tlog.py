"""The autopilot link's traffic as a .tlog: what ground stations and pymavlink's tools read.

Each record is the time (microseconds since the Unix epoch, big-endian uint64) followed by
the MAVLink packet as it went over the wire, in both directions. Written from the reader and
the sending threads under one lock, flushed at least once a second so a crash loses at most
that much.
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path

FLUSH_S = 1.0


class TlogWriter:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = path.open("ab")
        self._lock = threading.Lock()
        self._flushed = time.monotonic()

    def record(self, packet: bytes) -> None:
        stamp = struct.pack(">Q", int(time.time() * 1e6))
        with self._lock:
            if self._file.closed:
                return
            self._file.write(stamp + packet)
            if time.monotonic() - self._flushed >= FLUSH_S:
                self._file.flush()
                self._flushed = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()
