"""A small PX4-behaving MAVLink peer, the test double for the bridge's PX4 profile.

PX4 SITL cannot run here, so the bridge's PX4 path is tested against this peer over a real socket.
It is *not* a PX4 simulation; it speaks the part of PX4's MAVLink behaviour the bridge relies on:

- HEARTBEAT with MAV_AUTOPILOT_PX4 and PX4's custom_mode encoding
  (``custom_mode = main_mode << 16 | sub_mode << 24``; AUTO=4 with LOITER=3, TAKEOFF=2, LAND=6,
  PRECLAND=9; POSCTL=3, OFFBOARD=6...).
- Parameters encoded byte-wise (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): an INT32 travels
  as its four bytes in the float field.
- MAV_CMD_DO_SET_MODE (base mode 1, main, sub), COMPONENT_ARM_DISARM, NAV_TAKEOFF (param7 is an
  AMSL altitude; NaN = MIS_TAKEOFF_ALT above home), NAV_LAND (AUTO.LAND: outside a mission PX4
  ignores param2's precision mode), DO_REPOSITION (needs the CHANGE_MODE flag, else UNSUPPORTED;
  AMSL altitude; flies in AUTO.LOITER), SET_MESSAGE_INTERVAL; COMMAND_ACK for everything
  (UNSUPPORTED for the rest, TEMPORARILY_REJECTED for a mode it cannot enter yet).
- LANDING_TARGET used only with position_valid=1 in MAV_FRAME_LOCAL_NED (x/y/z the absolute
  target); another frame gives "landing target: coordinate frame N unsupported".
- AUTO.PRECLAND: horizontal approach at the current altitude until within PLD_HACC_RAD, then
  descent over the target; without a target for PLD_BTOUT it lands where it is (PX4's search
  climb is left out). Disarms COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after arming
  without a takeoff.

The physics, sensors and streams are the Copter simulator's (same model and message factories).
"""
from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilot_copter import CopterAutopilot
from .autopilot_params import ParamStore
from .vehicle_model import Setpoint

__all__ = ["PX4Autopilot", "make_px4_params", "PX4_MODES"]

M = mavlink
I32, F = M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_REAL32

PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
    "AUTO.PRECLAND": (4, 9), "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
_SIMULATED = {"POSCTL", "AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LAND", "AUTO.PRECLAND"}

PX4_PARAMS = [
    ("MAV_SYS_ID", 1, I32), ("PLD_HACC_RAD", 0.2, F), ("PLD_BTOUT", 5.0, F), ("PLD_FAPPR_ALT", 0.1, F),
    ("PLD_SRCH_ALT", 10.0, F), ("PLD_SRCH_TOUT", 10.0, F), ("PLD_MAX_SRCH", 3, I32), ("LTEST_MODE", 0, I32),
    ("RTL_PLD_MD", 0, I32), ("COM_DISARM_LAND", 2.0, F), ("COM_DISARM_PRFLT", 10.0, F),
    ("MIS_TAKEOFF_ALT", 2.5, F), ("MPC_LAND_SPEED", 0.7, F), ("MPC_Z_VEL_MAX_DN", 1.5, F),
    ("MPC_Z_VEL_MAX_UP", 3.0, F), ("MPC_XY_VEL_MAX", 5.0, F), ("MPC_LAND_ALT1", 10.0, F),
    ("SIM_SPEEDUP", 1.0, F), ("SIM_WIND_SPD", 0.0, F), ("SIM_WIND_DIR", 180.0, F),
    # Read by the shared machinery (rangefinder limits, lag); PX4 has its own names for these.
    ("RNGFND1_MIN_CM", 20, I32), ("RNGFND1_MAX_CM", 4000, I32), ("PLND_LAG", 0.02, F),
]


def make_px4_params(overrides=None) -> ParamStore:
    store = ParamStore(PX4_PARAMS)
    for k, v in (overrides or {}).items():
        if k not in store:
            raise ValueError(f"unknown PX4 test-double parameter {k!r}")
        store.set(k, v, force=True)
    return store


def _bytewise_encode(value: float, ptype: int) -> float:
    if ptype == I32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _bytewise_decode(raw: float, ptype: int) -> float:
    if ptype == I32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


class PX4Autopilot(CopterAutopilot):
    """PX4 test double (see the module docstring). Same constructor as :class:`CopterAutopilot`."""

    banner = ()
    ekf_texts = ()

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.mode = "AUTO.LOITER"
        self.target = None  # (N, E, D, t) of the last LANDING_TARGET
        self.wrong_frame = False
        self.hold = None  # (N, E, D) AUTO.LOITER / takeoff target
        self.default_streams_hz = {
            M.MAVLINK_MSG_ID_ATTITUDE: 50.0, M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
        }

    # -- modes --------------------------------------------------------------------------------
    def custom_mode(self) -> int:
        main, sub = PX4_MODES[self.mode]
        return (main << 16) | (sub << 24)

    def heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode.startswith("AUTO") or self.mode == "POSCTL":
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.mode.startswith("AUTO"):
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, self.custom_mode(),
                                           status, 3)

    def set_mode_px4(self, name: str) -> int:
        if name not in _SIMULATED:
            return M.MAV_RESULT_TEMPORARILY_REJECTED if name in PX4_MODES else M.MAV_RESULT_DENIED
        if not self.ekf_ready:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Switching to mode '%s' is currently not possible" % name)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        m = self.model
        if name in ("AUTO.LOITER", "POSCTL"):
            self.hold = np.array([*self._stopping_point(2.0), m.p_ned[2]])
        if name == "AUTO.LAND":
            self.hold = np.array([*self._stopping_point(2.0), m.p_ned[2]])
        if name == "AUTO.PRECLAND":
            self._precland_start = self.t
            self.hold = np.array([*self._stopping_point(2.0), m.p_ned[2]])
            self._pl_phase = "approach"
        self.mode = name
        return M.MAV_RESULT_ACCEPTED

    def set_mode(self, number, *, announce=True) -> bool:  # Copter's numeric API, unused by PX4 paths
        return False

    def landed_state(self) -> int:
        if self.land_complete:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode in ("AUTO.LAND", "AUTO.PRECLAND"):
            return M.MAV_LANDED_STATE_LANDING
        if self.mode == "AUTO.TAKEOFF":
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    # -- control --------------------------------------------------------------------------------
    def _setpoint(self, dt: float):
        m, p = self.model, self.params
        up, dn = p.raw("MPC_Z_VEL_MAX_UP"), p.raw("MPC_Z_VEL_MAX_DN")
        spd = p.raw("MPC_XY_VEL_MAX")
        if not m.armed:
            return None
        if self.land_complete and self.mode != "AUTO.TAKEOFF":
            return None
        if self.mode == "AUTO.TAKEOFF":
            if m.p_ned[2] <= self.hold[2] + 0.1:
                self.mode = "AUTO.LOITER"  # PX4 switches to Hold once the takeoff altitude is reached
            return Setpoint(xy_pos=self.hold[:2], z_pos=self.hold[2], speed_xy=spd, speed_up=up, speed_down=dn)
        if self.mode in ("AUTO.LOITER", "POSCTL"):
            return Setpoint(xy_pos=self.hold[:2], z_pos=self.hold[2], speed_xy=spd, speed_up=up, speed_down=dn)
        if self.mode == "AUTO.LAND":
            return Setpoint(xy_pos=self.hold[:2], z_vel=self._land_speed(), speed_up=up, speed_down=dn)
        if self.mode == "AUTO.PRECLAND":
            return self._precland_setpoint(spd, up, dn)
        return Setpoint(level=True, z_vel=0.0)

    def _land_speed(self) -> float:
        p = self.params
        alt = self.alt_above_ground()
        return p.raw("MPC_LAND_SPEED") if alt < p.raw("MPC_LAND_ALT1") else p.raw("MPC_Z_VEL_MAX_DN")

    def _precland_setpoint(self, spd, up, dn):
        p, m = self.params, self.model
        tgt = self.target
        fresh = tgt is not None and self.t - tgt[3] <= p.raw("PLD_BTOUT")
        if not fresh:
            if self.t - self._precland_start > p.raw("PLD_BTOUT"):
                self._pl_phase = "fallback"  # no target: land where we are (search climb not modelled)
            return Setpoint(xy_pos=self.hold[:2], z_vel=self._land_speed() if self._pl_phase == "fallback" else 0.0,
                            speed_xy=spd, speed_up=up, speed_down=dn)
        xy = np.array(tgt[:2])
        self.hold = np.array([xy[0], xy[1], m.p_ned[2]])
        if self._pl_phase == "approach":
            if np.hypot(*(m.p_ned[:2] - xy)) < p.raw("PLD_HACC_RAD"):
                self._pl_phase = "descend"
            return Setpoint(xy_pos=xy, z_pos=self._approach_alt(), speed_xy=spd, speed_up=up, speed_down=dn)
        return Setpoint(xy_pos=xy, z_vel=self._land_speed(), speed_xy=spd, speed_up=up, speed_down=dn)

    def _approach_alt(self) -> float:
        if not hasattr(self, "_approach_d") or self._pl_phase_start != self._precland_start:
            self._approach_d, self._pl_phase_start = float(self.model.p_ned[2]), self._precland_start
        return self._approach_d

    def _land_detector(self, sp) -> None:
        was = self.land_complete
        super()._land_detector(sp)
        if self.land_complete and not was:
            self._landed_at = self.t

    def _auto_disarm(self) -> None:
        if not self.armed:
            return
        p = self.params
        if not self.land_complete:
            return
        landed_at = getattr(self, "_landed_at", None)
        if landed_at is not None and self.t - landed_at >= p.raw("COM_DISARM_LAND"):
            self.disarm("landed")
        elif landed_at is None and self.t - self._armed_t >= p.raw("COM_DISARM_PRFLT"):
            self.disarm("preflight timeout")

    def arm(self, force: bool) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not force and not self.ekf_ready:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self.model.armed = True
        self._armed_t = self.t
        self._landed_at = None
        self.statustext(M.MAV_SEVERITY_INFO, "Armed by external command")
        self.on_event("armed", {"t_s": self.t})
        return M.MAV_RESULT_ACCEPTED

    def disarm(self, why: str) -> None:
        if self.armed:
            self.model.armed = False
            self.statustext(M.MAV_SEVERITY_INFO, "Disarmed by " + why)
            self.on_event("disarmed", {"t_s": self.t, "why": why, "p_ned": self.model.p_ned.tolist()})

    # -- commands -------------------------------------------------------------------------------
    def command(self, cmd, p, ch, frame):
        finite = all(math.isfinite(x) for x in p[:3])
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not finite or not (int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return M.MAV_RESULT_DENIED
            want = (int(p[1]), int(p[2]))
            for name, mm in PX4_MODES.items():
                if mm == want or (want[0] != 4 and mm == (want[0], 0)):
                    return self.set_mode_px4(name)
            return M.MAV_RESULT_DENIED
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not finite:
                return M.MAV_RESULT_DENIED
            force = abs(p[1] - 21196) < 0.5
            if p[0] == 1:
                return self.arm(force)
            if not self.land_complete and not force:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self.disarm("external command")
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or not self.land_complete:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            m = self.model
            if math.isfinite(p[6]):
                d = -(p[6] - self.home_lla[2])
            else:
                d = float(self.home_ned[2] - self.params.raw("MIS_TAKEOFF_ALT"))
            if d >= m.p_ned[2]:
                return M.MAV_RESULT_DENIED
            self.hold = np.array([m.p_ned[0], m.p_ned[1], d])
            self.mode = "AUTO.TAKEOFF"
            self.land_complete = False
            self._landed_since = None
            m.reset_integrators()
            self.on_event("takeoff", {"t_s": self.t})
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_NAV_LAND:
            return self.set_mode_px4("AUTO.LAND")
        if cmd == M.MAV_CMD_DO_REPOSITION:
            flags = int(p[1]) if math.isfinite(p[1]) else 0
            if not flags & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                return M.MAV_RESULT_UNSUPPORTED
            if not self.ekf_ready:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            m = self.model
            n, e = m.p_ned[0], m.p_ned[1]
            if frame is not None:  # COMMAND_INT: x/y are lat/lon * 1e7
                lat, lon = p[4] * 1e-7, p[5] * 1e-7
            else:
                lat, lon = p[4], p[5]
            if math.isfinite(lat) and math.isfinite(lon) and (lat or lon):
                n, e = self.latlon_to_ne(lat, lon)
            d = -(p[6] - self.home_lla[2]) if math.isfinite(p[6]) else m.p_ned[2]
            self.mode = "AUTO.LOITER"
            self.hold = np.array([n, e, d])
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p, ch)
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            msg = self.message(int(p[0])) if math.isfinite(p[0]) else None
            if msg is None:
                return M.MAV_RESULT_DENIED
            ch.send(msg)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if self.armed:
                return M.MAV_RESULT_DENIED
            self.reboot_requested = True
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _on_SET_MODE(self, msg, ch):
        pass  # PX4 handles SET_MODE too, but the bridge uses MAV_CMD_DO_SET_MODE

    def _on_SET_POSITION_TARGET_LOCAL_NED(self, msg, ch):
        pass  # used only in OFFBOARD, which this double does not simulate

    def _on_LANDING_TARGET(self, msg, ch):
        if msg.position_valid and msg.frame == M.MAV_FRAME_LOCAL_NED:
            if all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
                self.target = (msg.x, msg.y, msg.z, self.t)
        elif msg.position_valid and not self.wrong_frame:
            self.wrong_frame = True
            self.statustext(M.MAV_SEVERITY_CRITICAL, f"landing target: coordinate frame {msg.frame} unsupported")

    # -- parameters (byte-wise) -------------------------------------------------------------------
    def _param_value(self, name):
        vis = self.params.visible()
        t = self.params.type_of(name)
        return M.MAVLink_param_value_message(name.encode(), _bytewise_encode(self.params.raw(name), t), t,
                                             len(vis), vis.index(name))

    def _on_PARAM_SET(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\0")
        if name not in self.params:
            return
        if not self.params.set(name, _bytewise_decode(msg.param_value, self.params.type_of(name))):
            return
        self.send_all(self._param_value(name))

    def _on_TIMESYNC(self, msg, ch):
        pass
