"""Write the link's traffic as a telemetry log (``.tlog``), the format MAVLink tools read.

Each record is the 8-byte big-endian UNIX time in microseconds followed by the raw packet, as
pymavlink's ``mavlogfile`` writes it, so ``mavlogdump.py`` and ground stations replay it. Use as
the link's ``packet_hook``::

    with TlogWriter("flights/today/telemetry.tlog") as tlog:
        bridge = Bridge("tcp:127.0.0.1:5760", packet_hook=tlog)

Both directions go in (the autopilot's messages and the module's own). Times are UNIX time at the
moment of writing, mapped from the link's monotonic stamp by a fixed offset taken at start.
"""
from __future__ import annotations

import struct
import time
from pathlib import Path

__all__ = ["TlogWriter"]


class TlogWriter:
    """A ``packet_hook(t_s, direction, msg)`` that appends every packet to a ``.tlog`` file."""

    def __init__(self, path, *, time_fn=time.monotonic):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab")
        self._unix_minus_mono = time.time() - time_fn()
        self.n = 0

    def __call__(self, t_s: float, direction: str, msg) -> None:
        buf = msg.get_msgbuf()
        if not buf:
            return
        usec = int((t_s + self._unix_minus_mono) * 1e6)
        self._f.write(struct.pack(">Q", usec) + bytes(buf))
        self.n += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
