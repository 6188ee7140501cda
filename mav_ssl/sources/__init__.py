"""Frame sources: one interface, ``read() -> Frame | None``, for cameras, files and the simulator.

``None`` means the source has ended (end of file, camera gone, simulator stopped). A source that
only *skips* a frame (a late one) just returns the next one; the loop sees the gap in ``t_s``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Frame", "FrameSource"]


@dataclass(frozen=True, eq=False)
class Frame:
    """One captured image.

    Attributes
    ----------
    t_s : capture time on the module's monotonic clock (s), the clock telemetry is mapped onto.
    image : (H, W, 3) uint8 BGR or (H, W) uint8 gray, as OpenCV gives them.
    index : frame number from this source (gaps = dropped frames).
    pose : for simulated frames, the vehicle pose the image was rendered from (an object with
        ``p_ned_m`` (3,) and ``R_ned_body`` (3, 3)); None for real cameras. The loop must not use it.
    truth : for simulated frames, the renderer's ground truth; never read by the loop.
    """

    t_s: float
    image: np.ndarray
    index: int = 0
    pose: object | None = None
    truth: object | None = None


class FrameSource(Protocol):
    """What the loop reads frames from."""

    def read(self) -> Frame | None: ...

    def close(self) -> None: ...
