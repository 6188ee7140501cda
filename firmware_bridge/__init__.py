"""MAVLink bridge between the mav-ssl vision module and the autopilot (ArduPilot Copter or PX4).

- :class:`Bridge` (``firmware_bridge.decisions``): connect, telemetry, relocate / land_at / abort,
  status values; what the vision loop talks to.
- :class:`MavLink` (``firmware_bridge.link``): the link itself (transport, heartbeat, detection,
  health, commands with ACK and retries, parameters).
- :class:`VehicleState`, :class:`Pose` (``firmware_bridge.telemetry``): typed telemetry;
  ``Bridge.telemetry.gyro_at(t)`` / ``pose_at(t)`` look samples up at any local time.
- :class:`ClockSync` (``firmware_bridge.clock``): autopilot time → local monotonic time.
- :class:`ArduPilotProfile`, :class:`PX4Profile` (``firmware_bridge.profiles``).
- :class:`CommandResult` and the typed errors (``firmware_bridge.errors``).

See docs/flying.md for wiring, parameters and SITL.
"""
from .clock import ClockSync
from .decisions import Bridge, ConnectResult, LandingStatus, PrecLandStatus, StreamStatus
from .errors import (
    BridgeError,
    CommandNotSent,
    CommandRejected,
    CommandResult,
    CommandStatus,
    CommandTimeout,
    LinkLost,
    ParamError,
    ParamResult,
)
from .link import MavLink
from .profiles import ArduPilotProfile, AutopilotProfile, PX4Profile
from .telemetry import Pose, VehicleState

__all__ = [
    "Bridge", "ConnectResult", "LandingStatus", "PrecLandStatus", "StreamStatus", "MavLink",
    "ClockSync", "VehicleState", "Pose", "ArduPilotProfile", "AutopilotProfile", "PX4Profile",
    "CommandResult", "CommandStatus", "ParamResult", "BridgeError", "LinkLost", "CommandRejected",
    "CommandTimeout", "CommandNotSent", "ParamError",
]
