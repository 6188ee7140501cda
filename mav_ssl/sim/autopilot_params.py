"""Parameter table of a simulated autopilot (the PARAM_* protocol's store).

Values are kept as Python floats with the MAV_PARAM_TYPE the autopilot reports; integer types are
rounded on set. ``hidden`` hides a parameter from reads, sets and the list (ArduPilot hides a
group's parameters while its enable parameter, marked AP_PARAM_FLAG_ENABLE, is 0).
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["ParamStore"]

M = mavlink
_INT_RANGES = {
    M.MAV_PARAM_TYPE_INT8: (-128, 127), M.MAV_PARAM_TYPE_UINT8: (0, 255),
    M.MAV_PARAM_TYPE_INT16: (-32768, 32767), M.MAV_PARAM_TYPE_UINT16: (0, 65535),
    M.MAV_PARAM_TYPE_INT32: (-(2**31), 2**31 - 1), M.MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1),
}


class ParamStore:
    """Ordered typed parameters.

    Parameters
    ----------
    defs : sequence of (name, default, MAV_PARAM_TYPE).
    hidden : callable ``hidden(store, name) -> bool`` (None: nothing hidden).
    """

    def __init__(self, defs, hidden=None):
        self._order: list[str] = []
        self._values: dict[str, float] = {}
        self._types: dict[str, int] = {}
        for name, default, ptype in defs:
            if len(name) > 16:
                raise ValueError(f"parameter id {name!r} is longer than 16 characters")
            self._order.append(name)
            self._values[name] = float(default)
            self._types[name] = int(ptype)
        self._hidden = hidden

    def visible(self) -> list[str]:
        return [n for n in self._order if not self.is_hidden(n)]

    def is_hidden(self, name: str) -> bool:
        return self._hidden is not None and self._hidden(self, name)

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def raw(self, name: str) -> float:
        """Value regardless of visibility (the firmware's own view)."""
        return self._values[name]

    def get(self, name: str) -> float | None:
        if name not in self._values or self.is_hidden(name):
            return None
        return self._values[name]

    def type_of(self, name: str) -> int:
        return self._types[name]

    def set(self, name: str, value: float, *, force: bool = False) -> bool:
        """Set a visible parameter (``force``: also hidden ones, for command-line defaults).
        False for an unknown/hidden name or a non-finite value, as the firmware ignores those."""
        if name not in self._values or (self.is_hidden(name) and not force):
            return False
        if not math.isfinite(value):
            return False
        t = self._types[name]
        if t in _INT_RANGES:
            lo, hi = _INT_RANGES[t]
            value = float(min(max(int(round(value)), lo), hi))
        else:
            value = float(value)
        self._values[name] = value
        return True

    def index(self, name: str) -> int:
        return self.visible().index(name)

    def snapshot(self) -> dict[str, float]:
        return dict(self._values)
