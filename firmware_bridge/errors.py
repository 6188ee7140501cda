"""Typed outcomes of talking to the autopilot: :class:`CommandResult` and the errors it raises.

Every command returns a :class:`CommandResult` that says whether the autopilot accepted it, and
if not, why (the MAV_RESULT it answered, a timeout after bounded retries, a lost link, or a
command that was not sent at all). ``result.raise_for_status()`` turns a refusal into the typed
exception (:class:`CommandRejected`, :class:`CommandTimeout`, :class:`LinkLost`) for callers that
prefer exceptions; nothing is ever silently dropped — a refusal is also logged as a warning.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = [
    "BridgeError",
    "LinkLost",
    "CommandRejected",
    "CommandTimeout",
    "CommandNotSent",
    "ParamError",
    "CommandStatus",
    "CommandResult",
    "ParamResult",
    "mav_result_name",
    "mav_cmd_name",
]


def mav_result_name(result: int | None) -> str:
    """``MAV_RESULT_*`` name of a result code."""
    if result is None:
        return "none"
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name if e is not None else f"MAV_RESULT({result})"


def mav_cmd_name(command: int) -> str:
    """``MAV_CMD_*`` name of a command id."""
    e = mavlink.enums["MAV_CMD"].get(command)
    return e.name if e is not None else f"MAV_CMD({command})"


class BridgeError(Exception):
    """Base of the bridge's errors."""


class LinkLost(BridgeError):
    """The link to the autopilot is silent (or closed); nothing was or will be sent."""


class CommandRejected(BridgeError):
    """The autopilot answered with a MAV_RESULT other than ACCEPTED."""

    def __init__(self, message: str, command: str, result: int | None):
        super().__init__(message)
        self.command = command
        self.result = result
        self.result_name = mav_result_name(result)


class CommandTimeout(BridgeError):
    """No acknowledgement after all attempts."""


class CommandNotSent(BridgeError):
    """The bridge refused to send (bad arguments for the state, another command in flight)."""


class ParamError(BridgeError):
    """A parameter could not be read or set (no such parameter, no reply, value not taken)."""


class CommandStatus(enum.Enum):
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    TIMEOUT = "timeout"
    LINK_LOST = "link_lost"
    NOT_SENT = "not_sent"


@dataclass(frozen=True)
class CommandResult:
    """Outcome of one command (or of one decision made of several commands).

    Attributes
    ----------
    name : what was asked ("MAV_CMD_NAV_TAKEOFF", "relocate", ...).
    status : :class:`CommandStatus`.
    result : the MAV_RESULT the autopilot answered (None if it did not answer).
    attempts : how many times it was sent.
    message : one line for a human: what happened and why.
    statustext : STATUSTEXTs the autopilot sent while the command was pending (its own reason,
        e.g. "PreArm: Need Position Estimate").
    steps : the results of the commands a decision was made of.
    """

    name: str
    status: CommandStatus
    result: int | None = None
    attempts: int = 0
    message: str = ""
    statustext: tuple[str, ...] = ()
    steps: tuple["CommandResult", ...] = field(default=(), repr=False)

    @property
    def accepted(self) -> bool:
        return self.status is CommandStatus.ACCEPTED

    def __bool__(self) -> bool:
        return self.accepted

    @property
    def result_name(self) -> str:
        return mav_result_name(self.result)

    def raise_for_status(self) -> "CommandResult":
        """Return self if accepted, else raise the matching typed error."""
        if self.status is CommandStatus.ACCEPTED:
            return self
        if self.status is CommandStatus.REJECTED:
            raise CommandRejected(self.message, self.name, self.result)
        if self.status is CommandStatus.TIMEOUT:
            raise CommandTimeout(self.message)
        if self.status is CommandStatus.LINK_LOST:
            raise LinkLost(self.message)
        raise CommandNotSent(self.message)


@dataclass(frozen=True)
class ParamResult:
    """Outcome of reading or setting one parameter.

    Attributes
    ----------
    name : parameter id (e.g. "PLND_TYPE").
    ok : True if the autopilot reported the value (and, for a set, the value asked for).
    value : decoded value the autopilot reported (None without a reply).
    param_type : MAV_PARAM_TYPE of the reply.
    attempts : requests sent.
    message : one line for a human.
    """

    name: str
    ok: bool
    value: float | None = None
    param_type: int | None = None
    attempts: int = 0
    message: str = ""

    def __bool__(self) -> bool:
        return self.ok

    def raise_for_status(self) -> "ParamResult":
        if not self.ok:
            raise ParamError(self.message)
        return self
