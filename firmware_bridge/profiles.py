"""What differs between ArduPilot Copter and PX4 on the wire, in one place per autopilot.

A profile knows the autopilot's mode numbers, which streams to request, how parameters are
encoded in PARAM_VALUE/PARAM_SET, which frame LANDING_TARGET must use, and which mode an abort
goes to. The decision logic (:mod:`firmware_bridge.decisions`) asks the profile, never tests the
autopilot type itself.

Sources: ArduPilot Copter ``mode.h`` (mode numbers), ``AC_PrecLand_MAVLink.cpp`` (LANDING_TARGET
accepted only with ``position_valid=1`` in MAV_FRAME_BODY_FRD), ``GCS_Common.cpp`` (C-cast
parameter values); PX4 ``px4_custom_mode.h`` (``custom_mode = main << 16 | sub << 24``), the PX4
precision-landing guide (LANDING_TARGET in MAV_FRAME_LOCAL_NED; the Precision Land mode is entered
with MAV_CMD_DO_SET_MODE — MAV_CMD_NAV_LAND's precision parameter only acts in missions), and
PX4's byte-wise parameter encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = [
    "StreamRequest",
    "AutopilotProfile",
    "ArduPilotProfile",
    "PX4Profile",
    "profile_for_heartbeat",
    "COPTER_MODES",
    "PX4_MODES",
]

M = mavlink

#: ArduPilot Copter flight modes (``Mode::Number``).
COPTER_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27,
    "TURTLE": 28,
}

#: PX4 modes as (main_mode, sub_mode); custom_mode = main << 16 | sub << 24.
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6), "AUTO.FOLLOW_TARGET": (4, 8), "AUTO.PRECLAND": (4, 9),
    "AUTO.VTOL_TAKEOFF": (4, 10), "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
    "RATTITUDE": (8, 0),
}

#: Multirotor MAV_TYPEs the Copter profile accepts (Plane, Rover, Sub use other mode numbers).
_MULTIROTOR_TYPES = {
    M.MAV_TYPE_QUADROTOR, M.MAV_TYPE_COAXIAL, M.MAV_TYPE_HELICOPTER, M.MAV_TYPE_HEXAROTOR,
    M.MAV_TYPE_OCTOROTOR, M.MAV_TYPE_TRICOPTER, M.MAV_TYPE_DODECAROTOR,
    getattr(M, "MAV_TYPE_DECAROTOR", 35),
}


@dataclass(frozen=True)
class StreamRequest:
    """One telemetry stream: MAVLink message id, name, rate (Hz of autopilot time).

    ``alternatives`` are tried in order when the autopilot refuses the first (e.g. HIGHRES_IMU
    then SCALED_IMU for the gyro); ``required`` streams must arrive for the link to be ready.
    """

    name: str
    rate_hz: float
    required: bool = True
    alternatives: tuple[str, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return (self.name, *self.alternatives)


def _msg_id(name: str) -> int:
    return getattr(M, "MAVLINK_MSG_ID_" + name)


class AutopilotProfile:
    """Base class; see :class:`ArduPilotProfile` and :class:`PX4Profile`."""

    name = "generic"
    mav_autopilot = -1
    #: LANDING_TARGET frame this autopilot uses for position_valid=1 targets.
    landing_target_frame = M.MAV_FRAME_BODY_FRD
    #: Mode an abort switches to.
    abort_mode = ""
    #: Mode in which position targets / relocations are flown.
    guided_mode = ""
    #: Parameters precision landing needs: name -> required value.
    precland_params: dict[str, float] = {}
    #: The autopilot reads ``precland_params`` only at boot.
    precland_params_need_reboot = False

    def __init__(self, stream_rates_hz: dict[str, float] | None = None):
        self.streams = self.default_streams()
        if stream_rates_hz:
            known = {s.name for s in self.streams}
            unknown = set(stream_rates_hz) - known
            if unknown:
                raise ValueError(f"stream_rates_hz: unknown stream(s) {sorted(unknown)}; known: {sorted(known)}")
            self.streams = tuple(
                StreamRequest(s.name, float(stream_rates_hz.get(s.name, s.rate_hz)), s.required, s.alternatives)
                for s in self.streams
            )

    def default_streams(self) -> tuple[StreamRequest, ...]:
        """What the vision loop needs from any autopilot (both firmwares send these on request)."""
        return (
            StreamRequest("ATTITUDE", 50.0),
            StreamRequest("HIGHRES_IMU", 50.0, required=False, alternatives=("SCALED_IMU",)),
            StreamRequest("LOCAL_POSITION_NED", 20.0),
            StreamRequest("GLOBAL_POSITION_INT", 5.0),
            StreamRequest("DISTANCE_SENSOR", 10.0, required=False),
            StreamRequest("EXTENDED_SYS_STATE", 2.0),
        )

    @staticmethod
    def msg_id(name: str) -> int:
        return _msg_id(name)

    # -- modes ------------------------------------------------------------------------------
    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        raise NotImplementedError

    def set_mode_params(self, mode: str) -> tuple[float, ...]:
        """(param1..param7) of MAV_CMD_DO_SET_MODE for ``mode``; ValueError for an unknown mode."""
        raise NotImplementedError

    # -- parameters -----------------------------------------------------------------------------
    def encode_param(self, value: float, param_type: int) -> float:
        raise NotImplementedError

    def decode_param(self, raw: float, param_type: int) -> float:
        raise NotImplementedError

    def precision_land_mode(self) -> str | None:
        """Mode to enter for a precision landing, or None if landing is by MAV_CMD_NAV_LAND."""
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class ArduPilotProfile(AutopilotProfile):
    """ArduPilot Copter (multirotors)."""

    name = "ArduPilot"
    mav_autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    landing_target_frame = M.MAV_FRAME_BODY_FRD
    abort_mode = "BRAKE"
    guided_mode = "GUIDED"
    precland_params = {"PLND_ENABLED": 1.0, "PLND_TYPE": 1.0}
    precland_params_need_reboot = True

    def __init__(self, stream_rates_hz=None, *, abort_mode: str = "BRAKE"):
        super().__init__(stream_rates_hz)
        if abort_mode not in ("BRAKE", "LOITER"):
            raise ValueError(f"ArduPilot abort_mode must be BRAKE or LOITER, got {abort_mode!r}")
        self.abort_mode = abort_mode

    def default_streams(self):
        return super().default_streams() + (
            # Copter reports its guided target here: the only confirmation SET_POSITION_TARGET gets.
            StreamRequest("POSITION_TARGET_LOCAL_NED", 4.0, required=False),
        )

    def mode_name(self, base_mode, custom_mode):
        for k, v in COPTER_MODES.items():
            if v == custom_mode:
                return k
        return f"MODE({custom_mode})"

    def set_mode_params(self, mode):
        if mode not in COPTER_MODES:
            raise ValueError(f"unknown ArduPilot Copter mode {mode!r}; known: {sorted(COPTER_MODES)}")
        return (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_MODES[mode]), 0, 0, 0, 0, 0)

    def encode_param(self, value, param_type):
        return float(value)  # ArduPilot: C cast (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)

    def decode_param(self, raw, param_type):
        return float(raw)


_INT_FORMATS = {
    M.MAV_PARAM_TYPE_UINT8: "<B", M.MAV_PARAM_TYPE_INT8: "<b", M.MAV_PARAM_TYPE_UINT16: "<H",
    M.MAV_PARAM_TYPE_INT16: "<h", M.MAV_PARAM_TYPE_UINT32: "<I", M.MAV_PARAM_TYPE_INT32: "<i",
}


class PX4Profile(AutopilotProfile):
    """PX4 multicopter."""

    name = "PX4"
    mav_autopilot = M.MAV_AUTOPILOT_PX4
    landing_target_frame = M.MAV_FRAME_LOCAL_NED
    abort_mode = "AUTO.LOITER"
    guided_mode = "AUTO.LOITER"  # DO_REPOSITION flies in Hold (AUTO.LOITER)
    precland_params: dict[str, float] = {}
    precland_params_need_reboot = False

    def mode_name(self, base_mode, custom_mode):
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        for k, (mm, ss) in PX4_MODES.items():
            if mm == main and (ss == sub or (main != 4 and ss == 0)):
                return k
        return f"MODE({main}.{sub})"

    @staticmethod
    def custom_mode(mode: str) -> int:
        main, sub = PX4_MODES[mode]
        return (main << 16) | (sub << 24)

    def set_mode_params(self, mode):
        if mode not in PX4_MODES:
            raise ValueError(f"unknown PX4 mode {mode!r}; known: {sorted(PX4_MODES)}")
        main, sub = PX4_MODES[mode]
        return (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub), 0, 0, 0, 0)

    def encode_param(self, value, param_type):
        fmt = _INT_FORMATS.get(param_type)
        if fmt is None:
            return float(value)
        # Byte-wise: the integer's bytes sit in the float's 4 bytes (little-endian, zero padded).
        raw = struct.pack(fmt, int(round(value))).ljust(4, b"\0")
        return struct.unpack("<f", raw)[0]

    def decode_param(self, raw, param_type):
        fmt = _INT_FORMATS.get(param_type)
        if fmt is None:
            return float(raw)
        b = struct.pack("<f", raw)[: struct.calcsize(fmt)]
        return float(struct.unpack(fmt, b)[0])

    def precision_land_mode(self):
        return "AUTO.PRECLAND"


def profile_for_heartbeat(autopilot: int, vehicle_type: int, **kw) -> AutopilotProfile:
    """The profile for a HEARTBEAT's ``autopilot`` and ``type`` fields.

    Raises
    ------
    ValueError if the autopilot is neither ArduPilot (a multirotor) nor PX4.
    """
    if autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA:
        if vehicle_type not in _MULTIROTOR_TYPES:
            raise ValueError(
                f"ArduPilot vehicle of MAV_TYPE {vehicle_type} is not a multirotor; only Copter is supported"
            )
        return ArduPilotProfile(**kw)
    if autopilot == M.MAV_AUTOPILOT_PX4:
        kw.pop("abort_mode", None)
        return PX4Profile(**kw)
    raise ValueError(f"unsupported autopilot MAV_AUTOPILOT={autopilot} (ArduPilot and PX4 are supported)")
