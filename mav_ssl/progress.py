"""Progress for long jobs, on stderr so that ``--json`` output on stdout stays clean."""
from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: int | None = None, label: str = "", stream=None) -> Iterator[T]:
    """Yield ``items`` while drawing a bar on a terminal, or a line every ~10 % into a log file."""
    stream = stream or sys.stderr
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    tty = hasattr(stream, "isatty") and stream.isatty()
    t0 = time.monotonic()
    last_decile = -1
    i = 0
    for i, item in enumerate(items, 1):
        yield item
        elapsed = time.monotonic() - t0
        if total:
            frac = i / total
            if tty:
                bar = "#" * int(30 * frac)
                eta = elapsed / frac - elapsed if frac > 0 else 0.0
                stream.write(f"\r{label} [{bar:<30}] {i}/{total} {elapsed:5.1f}s eta {eta:5.1f}s")
                stream.flush()
            elif int(frac * 10) > last_decile:
                last_decile = int(frac * 10)
                stream.write(f"{label}: {i}/{total} ({elapsed:.1f}s)\n")
                stream.flush()
    if tty and total:
        stream.write("\n")
        stream.flush()


def info(msg: str, stream=None) -> None:
    """A line of human-readable text on stderr."""
    stream = stream or sys.stderr
    stream.write(msg + "\n")
    stream.flush()
