"""ArduPilot Copter as it behaves on the wire, driving :class:`MulticopterModel`.

This is the behaviour the module meets on a real Copter (4.x; sources: ``ArduCopter/GCS_Mavlink.cpp``,
``mode*.cpp``, ``libraries/AC_PrecLand``, ``GCS_Common.cpp``), reproduced where the module depends
on it and simplified elsewhere:

- Mode numbers of ``Mode::Number``; heartbeat with MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA,
  base_mode flags as Copter sets them. Simulated modes: STABILIZE, ALT_HOLD (no pilot: level, hold
  altitude), GUIDED, LOITER, POSHOLD (as LOITER), LAND, BRAKE. Other known modes are refused with
  a STATUSTEXT; unknown numbers give "No such mode".
- Position-needing modes and arming are refused until the EKF has an origin (``ekf_delay_s``
  after boot: "PreArm: Need Position Estimate"); LOCAL/GLOBAL_POSITION start only then.
- Disarms by itself DISARM_DELAY s after arming if it does not take off, and after landing in LAND.
- MAV_CMD_NAV_TAKEOFF (GUIDED, armed, landed), MAV_CMD_NAV_LAND (switch to LAND where it is; the
  command's lat/lon are ignored), NAV_LOITER_UNLIM, DO_SET_MODE/SET_MODE, ARM_DISARM (force
  21196), SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, CONDITION_YAW,
  DO_CHANGE_SPEED, DO_REPOSITION (COMMAND_INT), PREFLIGHT_REBOOT_SHUTDOWN (refused armed);
  everything else is ACKed MAV_RESULT_UNSUPPORTED. Commands for another system/component are
  ignored (no ACK), as Copter routes them elsewhere.
- SET_POSITION_TARGET_LOCAL_NED only in GUIDED, only in MAV_FRAME_LOCAL_NED, LOCAL_OFFSET_NED,
  BODY_NED, BODY_OFFSET_NED (another frame, or an invalid combination, makes GUIDED stop, as
  ``mode_guided.init(true)`` does); position, velocity (GUID_TIMEOUT s) or both.
- Precision landing (``AC_PrecLand``): the MAVLink backend exists only if PLND_TYPE was 1 at boot;
  the estimator runs while PLND_ENABLED is 1. LANDING_TARGET with position_valid=1 is used in
  MAV_FRAME_BODY_FRD (and LOCAL_FRD), needs distance > 0, otherwise "Plnd: Frame not supported";
  angle_x/angle_y are used when position_valid is 0. Measurements are rotated by the attitude
  PLND_LAG s old and filtered; "PrecLand: Target Found" at the first, "PrecLand: Init Complete"
  after 2 s of measurements no more than 0.5 s apart ("PrecLand: Init Failed" otherwise), and
  "PrecLand: Target Lost" 2 s after the last. In LAND the vehicle steers onto the target while
  descending, pauses the descent while farther than PLND_XY_DIST_MAX, and slows down between 2 m
  and 0.35 m (Copter's ``land_run_vertical_control``). Simplification: when the target is lost
  the descent continues straight down (PLND_STRICT=0 behaviour; no retries).
- While PLND_ENABLED is 0 the other PLND_* parameters are hidden (AP_PARAM_FLAG_ENABLE).
"""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilot_params import ParamStore
from .vehicle_model import MulticopterModel, Setpoint, sqrt_controller

__all__ = ["CopterAutopilot", "COPTER_PARAMS", "COPTER_MODE_NUMBERS"]

M = mavlink
I8, I16, I32, F = (M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT32,
                   M.MAV_PARAM_TYPE_REAL32)

COPTER_MODE_NUMBERS = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD",
    23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE",
}
_SIMULATED = {0, 2, 4, 5, 9, 16, 17}
_NEEDS_POSITION = {3, 4, 5, 6, 7, 16, 17, 19, 21, 23, 24, 27}
_GUIDED_FLAG_MODES = {3, 6, 5, 19, 23, 4, 7, 16, 17, 21}
_NOT_ARMABLE = {3, 6, 9, 17, 21, 27}

COPTER_PARAMS = [
    ("SYSID_THISMAV", 1, I16), ("SERIAL0_PROTOCOL", 2, I8), ("ANGLE_MAX", 3000, I16),
    ("DISARM_DELAY", 10, I8), ("GUID_TIMEOUT", 3.0, F),
    ("LAND_SPEED", 50, I16), ("LAND_SPEED_HIGH", 0, I16), ("LAND_ALT_LOW", 1000, I16),
    ("WPNAV_SPEED", 1000.0, F), ("WPNAV_SPEED_UP", 250.0, F), ("WPNAV_SPEED_DN", 150.0, F),
    ("WPNAV_ACCEL", 250.0, F), ("LOIT_BRK_ACCEL", 250.0, F),
    ("PLND_ENABLED", 0, I8), ("PLND_TYPE", 0, I8), ("PLND_YAW_ALIGN", 0, I16),
    ("PLND_LAND_OFS_X", 0, I8), ("PLND_LAND_OFS_Y", 0, I8), ("PLND_EST_TYPE", 1, I8),
    ("PLND_ACC_P_NSE", 2.5, F), ("PLND_LAG", 0.02, F), ("PLND_XY_DIST_MAX", 2.5, F),
    ("PLND_STRICT", 1, I8), ("PLND_RET_MAX", 4, I8), ("PLND_TIMEOUT", 4, I8),
    ("PLND_ALT_MIN", 0.75, F), ("PLND_ALT_MAX", 8.0, F), ("PLND_ORIENT", 25, I8),
    ("RNGFND1_TYPE", 100, I8), ("RNGFND1_MIN_CM", 20, I16), ("RNGFND1_MAX_CM", 4000, I16),
    ("RNGFND1_ORIENT", 25, I8),
    ("SIM_SPEEDUP", 1.0, F), ("SIM_WIND_SPD", 0.0, F), ("SIM_WIND_DIR", 180.0, F),
]


def _plnd_hidden(store: ParamStore, name: str) -> bool:
    return name.startswith("PLND_") and name != "PLND_ENABLED" and store.raw("PLND_ENABLED") == 0


def make_copter_params(overrides: dict[str, float] | None = None) -> ParamStore:
    store = ParamStore(COPTER_PARAMS, hidden=_plnd_hidden)
    for k, v in (overrides or {}).items():
        if k not in store:
            raise ValueError(f"unknown Copter parameter {k!r}")
        store.set(k, v, force=True)
    return store


class _PrecLand:
    """AC_PrecLand with the MAVLink (companion computer) backend, per the module docstring."""

    def __init__(self, ap: "CopterAutopilot", backend: bool):
        self.ap = ap
        self.backend = backend
        self.meas = None  # (los_body (3,), distance, frame, t)
        self.meas_used_t = None
        self.wrong_frame_sent = False
        self.initialized = False
        self.acquired = False
        self.init_t = 0.0
        self.last_update = -1e9
        self.x = np.zeros(2)  # absolute NE of the target (a static target: same as the KF on the offset)
        self.P = np.zeros(2)
        self.outliers = 0

    def handle(self, m, t: float) -> None:
        if not self.backend:
            return
        if m.position_valid == 1:
            if m.frame in (M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_LOCAL_FRD):
                if not (m.distance > 0 and math.isfinite(m.distance)):
                    return  # distance to target must be positive
                los = np.array([m.x, m.y, m.z], dtype=np.float64) / m.distance
            else:
                if not self.wrong_frame_sent:
                    self.wrong_frame_sent = True
                    self.ap.statustext(M.MAV_SEVERITY_INFO, "Plnd: Frame not supported ")
                return
        else:
            los = np.array([-math.tan(m.angle_y), math.tan(m.angle_x), 1.0])
            los /= np.linalg.norm(los)
        if not np.all(np.isfinite(los)):
            return
        self.meas = (los, float(m.distance), m.frame if m.position_valid == 1 else M.MAV_FRAME_BODY_FRD, t)

    @property
    def enabled(self) -> bool:
        return self.backend and self.ap.params.raw("PLND_ENABLED") == 1

    def target_acquired(self, t: float) -> bool:
        if t - self.last_update > 2.0:  # LANDING_TARGET_TIMEOUT_MS
            if self.acquired:
                self.ap.statustext(M.MAV_SEVERITY_CRITICAL, "PrecLand: Target Lost")
            self.initialized = False
            self.acquired = False
        return self.acquired

    def update(self, t: float, dt: float) -> None:
        if not self.enabled:
            return
        meas = self.meas
        if meas is not None and t - meas[3] > 1.0:  # the backend's line of sight is valid 1 s
            meas = None
        if self.initialized:
            self.P += (self.ap.params.raw("PLND_ACC_P_NSE") * dt) ** 2
        if meas is not None and meas[3] != self.meas_used_t:
            self.meas_used_t = meas[3]
            rel = self._rel_ned(meas, t)
            if rel is not None:
                p = self.ap.pose_delayed(t)[0]
                z_abs = p[:2] + rel[:2]
                var = (rel[2] * (0.01 + 0.01 * float(np.linalg.norm(self.ap.model.w_body))) + 0.02) ** 2
                if not self.initialized:
                    self.ap.statustext(M.MAV_SEVERITY_INFO, "PrecLand: Target Found")
                    self.x, self.P = z_abs.copy(), np.full(2, var)
                    self.initialized, self.init_t, self.last_update = True, t, t
                    self.outliers = 0
                else:
                    nis = (z_abs - self.x) ** 2 / (self.P + var)
                    if nis.max() < 3.0 or self.outliers >= 3:
                        k = self.P / (self.P + var)
                        self.x = self.x + k * (z_abs - self.x)
                        self.P = (1 - k) * self.P
                        self.last_update = t
                        self.outliers = 0
                    else:
                        self.outliers += 1
        # EKF_INIT: usable after 2 s of updates no more than 0.5 s apart.
        if not self.target_acquired(t) and self.initialized:
            if t - self.last_update > 0.5:
                self.initialized = False
                self.ap.statustext(M.MAV_SEVERITY_CRITICAL, "PrecLand: Init Failed")
            elif t - self.init_t > 2.0:
                self.acquired = True
                self.ap.statustext(M.MAV_SEVERITY_INFO, "PrecLand: Init Complete")

    def _rel_ned(self, meas, t: float):
        los, dist, frame, _ = meas
        if los[2] <= 0:  # must point along the approach vector (down)
            return None
        R = self.ap.pose_delayed(t)[1]
        if frame == M.MAV_FRAME_LOCAL_FRD:
            yaw = math.atan2(R[1, 0], R[0, 0])
            c, s = math.cos(yaw), math.sin(yaw)
            v = np.array([c * los[0] - s * los[1], s * los[0] + c * los[1], los[2]])
        else:
            v = R @ los
        if dist > 0:
            return v * dist
        rng = self.ap.range_m
        if rng is None or v[2] <= 0:
            return None
        return v * (rng / v[2])

    def target_ne(self) -> np.ndarray:
        ofs = np.array([self.ap.params.raw("PLND_LAND_OFS_X"), self.ap.params.raw("PLND_LAND_OFS_Y")]) * 0.01
        R = self.ap.model.R_ned_body
        return self.x + (R[:2, :2] @ ofs)


class CopterAutopilot:
    """One boot of the simulated Copter. The simulator makes a new one on every reboot.

    Parameters
    ----------
    model : the vehicle.
    params : the parameter store (survives reboots; the simulator passes the same one).
    send_all : ``send_all(msg)`` broadcasts to every channel (STATUSTEXT, PARAM_VALUE).
    rangefinder : ``rangefinder(origin_ned (3,), dir_ned (3,)) -> range_m`` (inf if nothing).
    ekf_delay_s : sim seconds after boot until the EKF has an origin.
    home_lla : (lat_deg, lon_deg, alt_m AMSL) of the local NED origin.
    on_event : ``on_event(kind, dict)`` for the truth log (touchdown, contact, armed...).
    """

    SYSTEM_ID = 1
    COMPONENT_ID = 1
    banner = ("ArduCopter V4.7.0-dev (mav-ssl sim)", "Frame: QUAD/X")
    ekf_texts = ("EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS")

    def __init__(self, model: MulticopterModel, params: ParamStore, *, send_all, rangefinder=None,
                 ekf_delay_s: float = 30.0, home_lla=(-35.363261, 149.165230, 584.0), on_event=None,
                 rng=None, unix_time_s: float | None = None):
        self.model = model
        self.params = params
        self.send_all = send_all
        self.rangefinder = rangefinder
        self.ekf_delay_s = float(ekf_delay_s)
        self.home_lla = home_lla
        self.on_event = on_event or (lambda kind, d: None)
        self.rng = np.random.default_rng(rng)
        self.unix0 = time.time() if unix_time_s is None else unix_time_s
        self.t = 0.0
        self.mode = 0
        self.land_complete = True
        self.ekf_ready = False
        self.home_ned = model.p_ned.copy()
        self.reboot_requested = False
        self.range_m: float | None = None
        self._range_raw = math.inf
        self._next_range_t = 0.0
        self._landed_since: float | None = None
        self._armed_landed_since: float | None = None
        self._history: deque = deque(maxlen=64)
        # Guided state.
        self.g_sub = "pos"
        self.g_pos = None
        self.g_vel = None
        self.g_vel_t = 0.0
        self.g_yaw = None
        self.hold_xy = model.p_ned[:2].copy()
        self.hold_z = float(model.p_ned[2])
        self._following = False
        self.n_received: dict[str, int] = {}
        #: Streams sent without being asked (msg id -> Hz); Copter sends none but HEARTBEAT.
        self.default_streams_hz: dict[int, float] = {}
        # AC_PrecLand::init() runs once at boot: the backend exists only if PLND_TYPE was 1 then.
        backend = "PLND_TYPE" in params and params.raw("PLND_TYPE") == 1
        self.precland = _PrecLand(self, backend=backend)
        self.speed_xy = params.raw("WPNAV_SPEED") * 0.01 if "WPNAV_SPEED" in params else 5.0

    # -- helpers ------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.model.armed

    def statustext(self, severity: int, text: str) -> None:
        self.send_all(M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def pose_delayed(self, t: float):
        """(p_ned, R_ned_body) PLND_LAG seconds ago (from the step history)."""
        lag = min(max(self.params.raw("PLND_LAG"), 0.02), 0.25)
        want = t - lag
        best = None
        for th, p, R in reversed(self._history):
            best = (p, R)
            if th <= want:
                break
        return best if best is not None else (self.model.p_ned, self.model.R_ned_body)

    def _stopping_point(self, accel: float) -> np.ndarray:
        v = self.model.v_ned[:2]
        s = float(np.hypot(*v))
        return self.model.p_ned[:2] + (v * s / (2 * accel) if s > 1e-3 else 0.0)

    def alt_above_ground(self) -> float:
        """Rangefinder altitude when in range, else height above home (as Copter's LAND uses)."""
        if self.range_m is not None:
            return self.range_m
        return float(self.home_ned[2] - self.model.p_ned[2])

    # -- modes --------------------------------------------------------------------------------
    def set_mode(self, number: int, *, announce=True) -> bool:
        name = COPTER_MODE_NUMBERS.get(number)
        if name is None:
            self.statustext(M.MAV_SEVERITY_WARNING, f"No such mode {number}")
            return False
        if number in _NEEDS_POSITION and not self.ekf_ready:
            self.statustext(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
            return False
        if number not in _SIMULATED:
            self.statustext(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: not simulated")
            return False
        if number == self.mode:
            return True
        m = self.model
        self.mode = number
        if number == 4:  # GUIDED: hold where we are (stopping point) until told otherwise
            self.g_sub, self.g_vel, self.g_yaw = "pos", None, None
            self.g_pos = np.array([*self._stopping_point(2.5), m.p_ned[2]])
            self.speed_xy = self.params.raw("WPNAV_SPEED") * 0.01
        elif number in (5, 16):
            self.hold_xy = self._stopping_point(self.params.raw("LOIT_BRK_ACCEL") * 0.01)
            self.hold_z = float(m.p_ned[2])
        elif number == 17:
            self.hold_xy, self.hold_z = self._stopping_point(5.0), float(m.p_ned[2])
        elif number == 9:
            self.hold_xy = self._stopping_point(2.5)
        elif number in (0, 2):
            self.hold_z = float(m.p_ned[2])
        return True

    def _setpoint(self, dt: float) -> Setpoint | None:
        m = self.model
        mode = self.mode
        p = self.params
        up, dn = p.raw("WPNAV_SPEED_UP") * 0.01, p.raw("WPNAV_SPEED_DN") * 0.01
        acc = p.raw("WPNAV_ACCEL") * 0.01
        if not m.armed:
            return None
        if self.land_complete and not (mode == 4 and self.g_sub == "takeoff"):
            return None  # on the ground: motors at idle until a takeoff
        if mode == 4:
            if self.g_sub == "vel":
                if self.t - self.g_vel_t > p.raw("GUID_TIMEOUT"):
                    self.g_sub, self.g_pos = "pos", np.array([*self._stopping_point(acc), m.p_ned[2]])
                else:
                    return Setpoint(xy_vel=self.g_vel[:2], z_vel=self.g_vel[2], yaw_rad=self.g_yaw,
                                    speed_xy=self.speed_xy, accel_xy=acc, speed_up=up, speed_down=dn)
            if self.g_sub == "posvel":
                return Setpoint(xy_pos=self.g_pos[:2], xy_vel=self.g_vel[:2], z_pos=self.g_pos[2],
                                yaw_rad=self.g_yaw, speed_xy=self.speed_xy, accel_xy=acc, speed_up=up, speed_down=dn)
            if self.g_sub == "takeoff" and m.p_ned[2] <= self.g_pos[2] + 0.1:
                self.g_sub = "pos"  # takeoff complete: hold the takeoff point
            return Setpoint(xy_pos=self.g_pos[:2], z_pos=self.g_pos[2], yaw_rad=self.g_yaw,
                            speed_xy=self.speed_xy, accel_xy=acc, speed_up=up, speed_down=dn)
        if mode in (5, 16):
            return Setpoint(xy_pos=self.hold_xy, z_pos=self.hold_z, accel_xy=acc, speed_up=up, speed_down=dn)
        if mode == 17:
            return Setpoint(xy_pos=self.hold_xy, z_pos=self.hold_z, accel_xy=5.0, speed_up=up, speed_down=dn)
        if mode in (0, 2):
            return Setpoint(level=True, z_pos=self.hold_z, speed_up=up, speed_down=dn)
        if mode == 9:
            return self._land_setpoint(acc, up, dn)
        return Setpoint(level=True, z_vel=0.0)

    def _land_setpoint(self, acc, up, dn) -> Setpoint:
        p = self.params
        m = self.model
        land_speed = abs(p.raw("LAND_SPEED")) * 0.01
        high = p.raw("LAND_SPEED_HIGH") * 0.01 or dn
        alt = self.alt_above_ground()
        # Copter: approach LAND_ALT_LOW fast (sqrt controller), then LAND_SPEED below it.
        low = max(p.raw("LAND_ALT_LOW") * 0.01, 1.0)
        climb = sqrt_controller(low - alt, 1.0, 2.5)  # negative = descend, up positive here
        climb = min(max(climb, -max(high, land_speed)), -land_speed)
        pl = self.precland
        xy = self.hold_xy
        if pl.enabled and pl.target_acquired(self.t):
            self._following = True
            xy = pl.target_ne()
            err = float(np.hypot(*(xy - m.p_ned[:2])))
            xy_max = p.raw("PLND_XY_DIST_MAX")
            if err > xy_max > 0:
                climb = 0.0  # doing precision landing but too far from the target: do not descend
            elif self.range_m is not None and 0.35 < self.range_m < 2.0:
                # Close to the ground: slow down in proportion to the error to land on target.
                max_desc = land_speed * 0.5
                slowdown = max(0.0, err * (max_desc / 0.15))
                climb = min(-0.10, -max_desc + slowdown)
        elif self._following:
            # Target lost: carry on straight down from here (PLND_STRICT=0 behaviour).
            self._following = False
            self.hold_xy = xy = self._stopping_point(acc)
        return Setpoint(xy_pos=xy, z_vel=-climb, accel_xy=acc, speed_up=up, speed_down=max(dn, land_speed))

    # -- the step -------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        self.t += dt
        m = self.model
        if not self.ekf_ready and self.t >= self.ekf_delay_s:
            self.ekf_ready = True
            self.home_ned = m.p_ned.copy()
            for text in self.ekf_texts:
                self.statustext(M.MAV_SEVERITY_INFO, text)
        # Wind from the SIM_ parameters (SIM_WIND_DIR: where it blows from, as in ArduPilot's SITL).
        spd, frm = self.params.raw("SIM_WIND_SPD"), math.radians(self.params.raw("SIM_WIND_DIR"))
        m.wind_mean = [-spd * math.cos(frm), -spd * math.sin(frm), 0.0]
        if self.t >= self._next_range_t:
            self._update_rangefinder()
            self._next_range_t = self.t + 0.05
        self.precland.update(self.t, dt)
        sp = self._setpoint(dt)
        m.step(dt, sp)
        self._history.append((self.t, m.p_ned, m.R_ned_body))
        for kind, d in m.events:
            self.on_event(kind, d)
            if kind == "liftoff" and m.armed:
                self.land_complete = False
        m.events.clear()
        self._land_detector(sp)
        self._auto_disarm()

    def _update_rangefinder(self) -> None:
        m = self.model
        if self.rangefinder is None:
            self.range_m, self._range_raw = None, math.inf
            return
        R = m.R_ned_body
        r = float(self.rangefinder(m.p_ned, R[:, 2]))
        r += float(self.rng.normal(0.0, 0.005)) if math.isfinite(r) else 0.0
        self._range_raw = r
        lo, hi = self.params.raw("RNGFND1_MIN_CM") * 0.01, self.params.raw("RNGFND1_MAX_CM") * 0.01
        self.range_m = r if lo <= r <= hi else None

    def _land_detector(self, sp: Setpoint | None) -> None:
        m = self.model
        if self.land_complete:
            return
        # Copter: throttle at its lower limit, no climb, for LAND_DETECTOR_TRIGGER_SEC (1 s).
        wants_down = sp is None or not m.armed or m.thrust < 0.95 * 9.80665
        if m.on_ground and wants_down:
            if self._landed_since is None:
                self._landed_since = self.t
            elif self.t - self._landed_since >= 1.0:
                self.land_complete = True
                self.on_event("land_complete", {"p_ned": m.p_ned.tolist(), "t_s": self.t})
                if self.mode == 9 and m.armed:
                    self.disarm("landed")
        else:
            self._landed_since = None

    def _auto_disarm(self) -> None:
        if not self.armed or not self.land_complete:
            self._armed_landed_since = None
            return
        if self._armed_landed_since is None:
            self._armed_landed_since = self.t
        delay = self.params.raw("DISARM_DELAY")
        if delay > 0 and self.t - self._armed_landed_since >= delay:
            self.disarm("auto disarm")

    def arm(self, force: bool) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if self.mode in _NOT_ARMABLE:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
            return M.MAV_RESULT_FAILED
        if not force and not self.ekf_ready:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
            return M.MAV_RESULT_FAILED
        self.model.armed = True
        self._armed_landed_since = self.t
        self.statustext(M.MAV_SEVERITY_INFO, "Arming motors")
        self.on_event("armed", {"t_s": self.t})
        return M.MAV_RESULT_ACCEPTED

    def disarm(self, why: str) -> None:
        if self.armed:
            self.model.armed = False
            self.statustext(M.MAV_SEVERITY_INFO, "Disarming motors")
            self.on_event("disarmed", {"t_s": self.t, "why": why, "p_ned": self.model.p_ned.tolist()})

    # -- incoming -------------------------------------------------------------------------------
    def _for_me(self, ts: int, tc: int) -> bool:
        return ts == self.SYSTEM_ID and tc in (0, self.COMPONENT_ID)

    def handle(self, msg, ch) -> None:
        name = msg.get_type()
        self.n_received[name] = self.n_received.get(name, 0) + 1
        h = getattr(self, "_on_" + name, None)
        if h is not None:
            h(msg, ch)

    def _ack(self, ch, msg, command: int, result: int) -> None:
        ch.send(M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_COMMAND_LONG(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        res = self.command(msg.command, p, ch, frame=None)
        if res is not None:
            self._ack(ch, msg, msg.command, res)

    def _on_COMMAND_INT(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        res = self.command(msg.command, p, ch, frame=msg.frame)
        if res is not None:
            self._ack(ch, msg, msg.command, res)

    def _on_SET_MODE(self, msg, ch):
        if msg.target_system != self.SYSTEM_ID:
            return
        ok = (msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self.set_mode(msg.custom_mode)
        # Copter ACKs SET_MODE with command id 11 (the message id), as GCS_Common does.
        self._ack(ch, msg, M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED)

    def command(self, cmd: int, p: list, ch, frame) -> int | None:
        finite = all(math.isfinite(x) for x in p[:4])
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not finite:
                return M.MAV_RESULT_FAILED
            force = abs(p[1] - 21196) < 0.5
            if p[0] == 1:
                return self.arm(force)
            if p[0] == 0:
                if not self.land_complete and not force:
                    return M.MAV_RESULT_FAILED
                self.disarm("command")
                return M.MAV_RESULT_ACCEPTED
            return M.MAV_RESULT_FAILED
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not finite or not (int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return M.MAV_RESULT_FAILED
            return M.MAV_RESULT_ACCEPTED if self.set_mode(int(p[1])) else M.MAV_RESULT_FAILED
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            if frame is not None and frame != M.MAV_FRAME_GLOBAL_RELATIVE_ALT:
                return M.MAV_RESULT_DENIED
            return self._takeoff(p[6])
        if cmd in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_VTOL_LAND):
            return M.MAV_RESULT_ACCEPTED if self.set_mode(9) else M.MAV_RESULT_FAILED
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            return M.MAV_RESULT_ACCEPTED if self.set_mode(5) else M.MAV_RESULT_FAILED
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return M.MAV_RESULT_ACCEPTED if self.set_mode(6) else M.MAV_RESULT_FAILED
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p, ch)
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if not math.isfinite(p[0]):
                return M.MAV_RESULT_FAILED
            msg = self.message(int(p[0]))
            if msg is None:
                return M.MAV_RESULT_FAILED
            ch.send(msg)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            ch.send(self.message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if self.armed:
                return M.MAV_RESULT_FAILED
            if not (p[0] == 1 or p[0] == 3):
                return M.MAV_RESULT_UNSUPPORTED
            self.reboot_requested = True
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_CONDITION_YAW:
            if self.mode != 4 or not finite:
                return M.MAV_RESULT_FAILED
            yaw = math.radians(p[0])
            if p[3] == 1:  # relative
                yaw = self.model.euler()[2] + math.radians(p[0]) * (1 if p[2] >= 0 else -1)
            self.g_yaw = yaw
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if not finite or p[1] <= 0:
                return M.MAV_RESULT_FAILED
            self.speed_xy = float(p[1])
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_REPOSITION and frame is not None:
            return self._reposition(p, frame)
        return M.MAV_RESULT_UNSUPPORTED

    def _takeoff(self, alt_m: float) -> int:
        if self.mode != 4 or not self.armed or not self.land_complete or not math.isfinite(alt_m):
            return M.MAV_RESULT_FAILED
        m = self.model
        target_d = float(self.home_ned[2] - max(alt_m, 0.5))
        if target_d >= m.p_ned[2]:
            return M.MAV_RESULT_FAILED
        self.g_sub = "takeoff"
        self.g_pos = np.array([m.p_ned[0], m.p_ned[1], target_d])
        m.reset_integrators()
        self.land_complete = False
        self._landed_since = None
        self.on_event("takeoff", {"t_s": self.t, "altitude_m": alt_m})
        return M.MAV_RESULT_ACCEPTED

    def _reposition(self, p, frame) -> int:
        change = int(p[1]) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE if math.isfinite(p[1]) else 0
        if self.mode != 4 and not change:
            return M.MAV_RESULT_DENIED
        lat, lon = p[4] * 1e-7, p[5] * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(p[6]):
            return M.MAV_RESULT_DENIED
        n, e = self.latlon_to_ne(lat, lon)
        if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            d = -(p[6] - self.home_lla[2])
        elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = float(self.home_ned[2] - p[6])
        else:
            return M.MAV_RESULT_DENIED
        if self.mode != 4 and not self.set_mode(4):
            return M.MAV_RESULT_FAILED
        self.g_sub, self.g_pos = "pos", np.array([n, e, d])
        return M.MAV_RESULT_ACCEPTED

    def _set_interval(self, p, ch) -> int:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return M.MAV_RESULT_FAILED
        msg_id, us = int(p[0]), int(p[1])
        if msg_id not in STREAMABLE:
            return M.MAV_RESULT_FAILED
        if us == -1:
            ch.set_interval(msg_id, None, self.t)
        elif us == 0:
            ch.set_interval(msg_id, None, self.t)  # default rate: nothing is streamed by default here
        else:
            ch.set_interval(msg_id, min(max(us, 1000), 60_000_000) * 1e-6, self.t)
        return M.MAV_RESULT_ACCEPTED

    def _on_SET_POSITION_TARGET_LOCAL_NED(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        if self.mode != 4:
            return  # ignored outside GUIDED
        m = self.model
        fr = msg.coordinate_frame
        stop = lambda: self.set_mode_guided_stop()  # noqa: E731
        if fr not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                      M.MAV_FRAME_BODY_OFFSET_NED):
            return stop()
        tm = msg.type_mask
        pos_ign = (tm & 0b111) != 0
        vel_ign = (tm & 0b111000) != 0
        acc_ign = (tm & 0b111000000) != 0
        force = tm & M.POSITION_TARGET_TYPEMASK_FORCE_SET
        yaw_ign = tm & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        if force and not acc_ign:
            return stop()
        yaw = m.euler()[2]
        body = fr in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)

        def rot(x, y):
            c, s = math.cos(yaw), math.sin(yaw)
            return (c * x - s * y, s * x + c * y) if body else (x, y)

        pos = vel = None
        if not pos_ign:
            if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
                return stop()
            x, y = rot(msg.x, msg.y)
            pos = np.array([x, y, msg.z])
            if fr != M.MAV_FRAME_LOCAL_NED:
                if not self.ekf_ready:
                    return stop()
                pos = pos + m.p_ned
        if not vel_ign:
            vels = (msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(v) for v in vels) or max(abs(v) for v in vels) > 100:
                return stop()
            vx, vy = rot(msg.vx, msg.vy)
            vel = np.array([vx, vy, msg.vz])
        if not yaw_ign and math.isfinite(msg.yaw):
            self.g_yaw = msg.yaw + (yaw if body else 0.0)
        if pos is not None and vel is None and acc_ign:
            self.g_sub, self.g_pos = "pos", pos
        elif pos is None and vel is not None:
            self.g_sub, self.g_vel, self.g_vel_t = "vel", vel, self.t
        elif pos is not None and vel is not None:
            self.g_sub, self.g_pos, self.g_vel, self.g_vel_t = "posvel", pos, vel, self.t
        else:
            stop()

    def set_mode_guided_stop(self) -> None:
        m = self.model
        self.g_sub, self.g_vel = "pos", None
        self.g_pos = np.array([*self._stopping_point(2.5), m.p_ned[2]])

    def _on_LANDING_TARGET(self, msg, ch):
        self.precland.handle(msg, self.t)

    def _on_PARAM_REQUEST_READ(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\0")
        vis = self.params.visible()
        if msg.param_index >= 0:
            if msg.param_index >= len(vis):
                return
            name = vis[msg.param_index]
        if self.params.get(name) is None:
            return  # unknown or hidden: Copter does not answer
        ch.send(self._param_value(name))

    def _on_PARAM_REQUEST_LIST(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        for name in self.params.visible():
            ch.send(self._param_value(name))

    def _on_PARAM_SET(self, msg, ch):
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\0")
        # ArduPilot takes the value as a C cast and ignores the message's param_type.
        if not self.params.set(name, msg.param_value):
            return  # unknown, hidden or NaN/inf: ignored without a reply
        self.send_all(self._param_value(name))

    def _param_value(self, name: str):
        vis = self.params.visible()
        return M.MAVLink_param_value_message(name.encode(), self.params.raw(name), self.params.type_of(name),
                                             len(vis), vis.index(name))

    def _on_TIMESYNC(self, msg, ch):
        if msg.tc1 == 0:
            ch.send(M.MAVLink_timesync_message(int(self.t * 1e9), msg.ts1, msg.get_srcSystem(), msg.get_srcComponent()))

    # -- outgoing -----------------------------------------------------------------------------
    def heartbeat(self):
        base = (M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.mode in _GUIDED_FLAG_MODES:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                                           status, 3)

    def landed_state(self) -> int:
        if self.land_complete:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == 9:
            return M.MAV_LANDED_STATE_LANDING
        if self.mode == 4 and self.g_sub == "takeoff":
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    def ne_to_latlon(self, n: float, e: float) -> tuple[float, float]:
        lat0, lon0, _ = self.home_lla
        # WGS-84 radii of curvature at the origin (local tangent plane).
        s = math.sin(math.radians(lat0))
        w = math.sqrt(1 - 6.69437999014e-3 * s * s)
        rm, rn = 6378137.0 * (1 - 6.69437999014e-3) / w**3, 6378137.0 / w
        return lat0 + math.degrees(n / rm), lon0 + math.degrees(e / (rn * math.cos(math.radians(lat0))))

    def latlon_to_ne(self, lat: float, lon: float) -> tuple[float, float]:
        lat0, lon0, _ = self.home_lla
        s = math.sin(math.radians(lat0))
        w = math.sqrt(1 - 6.69437999014e-3 * s * s)
        rm, rn = 6378137.0 * (1 - 6.69437999014e-3) / w**3, 6378137.0 / w
        return math.radians(lat - lat0) * rm, math.radians(lon - lon0) * rn * math.cos(math.radians(lat0))

    def message(self, msg_id: int):
        """The message ``msg_id`` as this autopilot would send it now, or None."""
        f = _FACTORIES.get(msg_id)
        return f(self) if f is not None else None


def _ms(ap) -> int:
    return int(ap.t * 1000) & 0xFFFFFFFF


def _attitude(ap):
    r, p, y = ap.model.euler()
    w = ap.model.w_body + ap.rng.normal(0.0, 0.0005, 3)  # EKF-corrected gyro: bias removed
    return M.MAVLink_attitude_message(_ms(ap), r, p, y, *map(float, w))


def _scaled_imu(ap):
    a = ap.model.accel_body() / 9.80665 * 1000.0
    g = np.clip(np.round(ap.model.gyro() * 1000.0), -32768, 32767)
    a = np.clip(np.round(a), -32768, 32767)
    return M.MAVLink_scaled_imu_message(_ms(ap), *map(int, a), *map(int, g), 200, 10, 400, 2500)


def _highres_imu(ap):
    a = ap.model.accel_body()
    g = ap.model.gyro()
    alt = -float(ap.model.p_ned[2]) + ap.home_lla[2]
    return M.MAVLink_highres_imu_message(int(ap.t * 1e6), *map(float, a), *map(float, g), 0.2, 0.01, 0.4,
                                         1013.25 - alt * 0.12, 0.0, alt, 25.0, 0x1FFF, 0)


def _local_position(ap):
    if not ap.ekf_ready:
        return None
    p, v = ap.model.p_ned, ap.model.v_ned
    return M.MAVLink_local_position_ned_message(_ms(ap), *map(float, p), *map(float, v))


def _global_position(ap):
    if not ap.ekf_ready:
        return None
    p, v = ap.model.p_ned, ap.model.v_ned
    lat, lon = ap.ne_to_latlon(p[0], p[1])
    alt = ap.home_lla[2] - p[2]
    rel = ap.home_ned[2] - p[2]
    hdg = int(round(math.degrees(ap.model.euler()[2]) % 360 * 100)) % 36000
    vv = np.clip(np.round(v * 100), -32768, 32767)
    return M.MAVLink_global_position_int_message(_ms(ap), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                 int(round(alt * 1000)), int(round(rel * 1000)), *map(int, vv), hdg)


def _distance_sensor(ap):
    if ap.rangefinder is None:
        return None
    lo, hi = int(ap.params.raw("RNGFND1_MIN_CM")), int(ap.params.raw("RNGFND1_MAX_CM"))
    r = ap._range_raw
    cm = hi + 1 if not math.isfinite(r) else int(round(min(r * 100, hi + 1)))
    quality = 100 if ap.range_m is not None else 1
    return M.MAVLink_distance_sensor_message(_ms(ap), lo, hi, max(cm, 0), M.MAV_DISTANCE_SENSOR_LASER, 0,
                                             M.MAV_SENSOR_ROTATION_PITCH_270, 0, 0.0, 0.0, (0, 0, 0, 0), quality)


def _extended_sys_state(ap):
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, ap.landed_state())


def _position_target(ap):
    if ap.mode != 4 or ap.g_pos is None or ap.g_sub == "vel":
        return None
    ign = 0b110111111000  # velocity, acceleration, yaw, yaw rate ignored: a position target
    return M.MAVLink_position_target_local_ned_message(_ms(ap), M.MAV_FRAME_LOCAL_NED, ign, *map(float, ap.g_pos),
                                                       0, 0, 0, 0, 0, 0, 0, 0)


def _sys_status(ap):
    sensors = 0x0020FC2F
    return M.MAVLink_sys_status_message(sensors, sensors, sensors, 200, 12600, 500, 95, 0, 0, 0, 0, 0, 0)


def _system_time(ap):
    return M.MAVLink_system_time_message(int((ap.unix0 + ap.t) * 1e6), _ms(ap))


def _vfr_hud(ap):
    v = ap.model.v_ned
    hdg = int(math.degrees(ap.model.euler()[2]) % 360)
    thr = int(min(100, ap.model.thrust / 9.80665 * 50))
    return M.MAVLink_vfr_hud_message(float(np.hypot(*v[:2])), float(np.hypot(*v[:2])), hdg, thr,
                                     float(ap.home_lla[2] - ap.model.p_ned[2]), float(-v[2]))


def _home_position(ap):
    if not ap.ekf_ready:
        return None
    h = ap.home_ned
    lat, lon = ap.ne_to_latlon(h[0], h[1])
    return M.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int((ap.home_lla[2] - h[2]) * 1000),
                                           float(h[0]), float(h[1]), float(h[2]), (1, 0, 0, 0), 0, 0, 0,
                                           int(ap.t * 1e6))


def _autopilot_version(ap):
    caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
    return M.MAVLink_autopilot_version_message(caps, 0x04070000, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0,
                                               bytes(18))


_FACTORIES = {
    M.MAVLINK_MSG_ID_HEARTBEAT: lambda ap: ap.heartbeat(),
    M.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    M.MAVLINK_MSG_ID_SCALED_IMU: _scaled_imu,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: _distance_sensor,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: _position_target,
    M.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    M.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
    M.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
}
#: Messages MAV_CMD_SET_MESSAGE_INTERVAL can stream (the rest are one-shot, by REQUEST_MESSAGE).
STREAMABLE = set(_FACTORIES) - {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
