"""Telemetry in: a typed vehicle state on the module's clock, and look-ups at any frame time.

The autopilot's messages are decoded here into :class:`VehicleState` (frozen, the latest of
everything) and kept in short ring buffers stamped with *autopilot* time. Look-ups at a local time
(:meth:`Telemetry.gyro_at`, :meth:`Telemetry.pose_at`) convert that time with the current
:class:`~firmware_bridge.clock.ClockSync` mapping and interpolate in autopilot time, so a better
clock estimate later also improves look-ups of older samples.

Units and frames follow MAVLink: body FRD, local NED (origin = the autopilot's EKF origin), rates
in rad/s, positions in m, times in s. Messages with non-finite or absurd fields are rejected (and
counted in :attr:`Telemetry.rejected`), never folded into the state.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from mav_ssl.geometry import euler_to_R, so3_exp, so3_log

from .clock import ClockSync

__all__ = ["VehicleState", "Pose", "Telemetry", "LANDED_STATES"]

#: MAV_LANDED_STATE values by name.
LANDED_STATES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}

#: Largest plausible magnitudes; beyond these a field is nonsense, not telemetry.
_MAX_RATE_RAD_S = 50.0
_MAX_POS_M = 1e6
_MAX_VEL_M_S = 200.0


@dataclass(frozen=True, eq=False)
class VehicleState:
    """The latest state of the vehicle as the autopilot reports it.

    Fields that have not been received yet are ``None``. Times ``*_t_s`` are local monotonic
    seconds of the sample (mapped from the autopilot's stamp), ``t_s`` the newest of them.

    Attributes
    ----------
    t_s : local time of the newest sample folded in.
    t_remote_s : autopilot time of that sample (s since autopilot boot).
    link_ok : False while the link is lost.
    autopilot : "ArduPilot" / "PX4" / None before the first heartbeat.
    armed : from HEARTBEAT base_mode.
    mode : mode name of the autopilot's profile (e.g. "GUIDED", "AUTO.LOITER").
    custom_mode : raw HEARTBEAT custom_mode.
    landed_state : "ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING", "UNDEFINED" (EXTENDED_SYS_STATE).
    attitude_t_s, roll_rad, pitch_rad, yaw_rad : ATTITUDE.
    R_ned_body : (3, 3) float64, body FRD → NED.
    rates_rad_s : (3,) body rates (FRD) from ATTITUDE.
    gyro_t_s, gyro_rad_s : newest IMU gyro sample (HIGHRES_IMU or SCALED_IMU), body FRD, rad/s.
    position_t_s, p_ned_m, v_ned_m_s : LOCAL_POSITION_NED, (3,) each.
    global_t_s, lat_deg, lon_deg, alt_amsl_m, relative_alt_m : GLOBAL_POSITION_INT.
    range_t_s, range_down_m : downward DISTANCE_SENSOR (None when out of range).
    boot_count : how often the autopilot was seen to reboot since the link came up.
    """

    t_s: float | None = None
    t_remote_s: float | None = None
    link_ok: bool = False
    autopilot: str | None = None
    armed: bool | None = None
    mode: str | None = None
    custom_mode: int | None = None
    landed_state: str | None = None
    attitude_t_s: float | None = None
    roll_rad: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None
    R_ned_body: np.ndarray | None = None
    rates_rad_s: np.ndarray | None = None
    gyro_t_s: float | None = None
    gyro_rad_s: np.ndarray | None = None
    position_t_s: float | None = None
    p_ned_m: np.ndarray | None = None
    v_ned_m_s: np.ndarray | None = None
    global_t_s: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    relative_alt_m: float | None = None
    range_t_s: float | None = None
    range_down_m: float | None = None
    boot_count: int = 0

    @property
    def in_air(self) -> bool | None:
        """True when EXTENDED_SYS_STATE says the vehicle is not on the ground."""
        if self.landed_state is None:
            return None
        return self.landed_state in ("IN_AIR", "TAKEOFF", "LANDING")


@dataclass(frozen=True, eq=False)
class Pose:
    """Vehicle pose interpolated at one local time.

    Attributes
    ----------
    t_s : the local time asked for.
    p_ned_m : (3,) position, local NED, m.
    R_ned_body : (3, 3) attitude, body FRD → NED.
    v_ned_m_s : (3,) velocity, NED, m/s.
    valid : False when the buffers do not cover ``t_s`` (then the arrays are NaN).
    reason : why not valid ("" when valid).
    """

    t_s: float
    p_ned_m: np.ndarray
    R_ned_body: np.ndarray
    v_ned_m_s: np.ndarray
    valid: bool
    reason: str = ""


class _Ring:
    """Fixed-size ring of (t_remote, vector) samples; ordered views for interpolation."""

    def __init__(self, n: int, width: int):
        self.t = np.full(n, np.nan)
        self.x = np.full((n, width), np.nan)
        self.n = 0
        self.i = 0

    def push(self, t: float, x) -> None:
        # Out-of-order stamps (possible across two sources of one message type) are dropped:
        # interpolation needs increasing times.
        if self.n and t <= self.t[(self.i - 1) % len(self.t)]:
            return
        self.t[self.i] = t
        self.x[self.i] = x
        self.i = (self.i + 1) % len(self.t)
        self.n = min(self.n + 1, len(self.t))

    def clear(self) -> None:
        self.n = self.i = 0

    def ordered(self) -> tuple[np.ndarray, np.ndarray]:
        if self.n < len(self.t):
            return self.t[: self.n], self.x[: self.n]
        idx = np.r_[self.i : len(self.t), 0 : self.i]
        return self.t[idx], self.x[idx]


def _finite(*vals) -> bool:
    return all(v is not None and math.isfinite(v) for v in vals)


class Telemetry:
    """Decodes autopilot messages into a :class:`VehicleState` and time-indexed buffers.

    Parameters
    ----------
    clock : the :class:`ClockSync` of this link (shared with the link, which feeds it).
    gyro_source : "auto" (HIGHRES_IMU if sent, else SCALED_IMU, else ATTITUDE rates),
        "highres_imu", "scaled_imu" or "attitude".
    buffer_len : samples kept per buffer (at 50 Hz, 1024 ≈ 20 s of autopilot time).
    max_extrapolation_s : how far (autopilot s) a look-up may reach past the newest sample.
    """

    def __init__(self, clock: ClockSync, *, gyro_source: str = "auto", buffer_len: int = 1024,
                 max_extrapolation_s: float = 0.05):
        if gyro_source not in ("auto", "highres_imu", "scaled_imu", "attitude"):
            raise ValueError(f"gyro_source must be auto/highres_imu/scaled_imu/attitude, got {gyro_source!r}")
        self.clock = clock
        self.gyro_source = gyro_source
        self.max_extrapolation_s = float(max_extrapolation_s)
        self._att = _Ring(buffer_len, 6)  # roll, pitch, yaw, p, q, r
        self._gyro = {"highres_imu": _Ring(buffer_len, 3), "scaled_imu": _Ring(buffer_len, 3)}
        self._pos = _Ring(buffer_len, 6)  # N, E, D, vN, vE, vD
        self.state = VehicleState()
        self.rejected: Counter[str] = Counter()
        self.received: Counter[str] = Counter()

    def clear(self) -> None:
        """Drop the buffered samples (after a reboot, old autopilot stamps mean nothing)."""
        self._att.clear()
        self._pos.clear()
        for r in self._gyro.values():
            r.clear()

    # -- decoding ---------------------------------------------------------------------------
    def _stamp(self, t_remote_s: float) -> float:
        return float(self.clock.to_local(t_remote_s))

    def _bump(self, t_remote_s: float, **changes) -> None:
        t = self._stamp(t_remote_s)
        self.state = replace(self.state, t_s=t, t_remote_s=t_remote_s, **changes)

    def _reject(self, name: str) -> None:
        self.rejected[name] += 1

    def handle(self, msg, t_remote_s: float | None) -> bool:
        """Fold one message in. ``t_remote_s`` is its autopilot stamp in s (None if it has none
        or the clock rejected it). Returns False if the message was rejected as nonsensical."""
        name = msg.get_type()
        handler = getattr(self, "_on_" + name, None)
        if handler is None:
            return True
        self.received[name] += 1
        if name not in ("HEARTBEAT", "EXTENDED_SYS_STATE") and (t_remote_s is None or not self.clock.valid):
            self._reject(name)
            return False
        ok = handler(msg, t_remote_s)
        if not ok:
            self._reject(name)
        return ok

    def set_link(self, ok: bool) -> None:
        self.state = replace(self.state, link_ok=ok)

    def set_mode(self, *, autopilot: str, armed: bool, mode: str, custom_mode: int) -> None:
        """From the link's HEARTBEAT handling (the profile decodes the mode)."""
        self.state = replace(self.state, autopilot=autopilot, armed=armed, mode=mode, custom_mode=custom_mode)

    def note_reboot(self) -> None:
        """The autopilot restarted: samples of its previous boot are gone from buffers and state."""
        self.clear()
        st = self.state
        self.state = VehicleState(link_ok=st.link_ok, autopilot=st.autopilot, armed=st.armed, mode=st.mode,
                                  custom_mode=st.custom_mode, boot_count=st.boot_count + 1)

    def _on_EXTENDED_SYS_STATE(self, m, t):
        name = LANDED_STATES.get(m.landed_state)
        if name is None:
            return False
        self.state = replace(self.state, landed_state=name)
        return True

    def _on_ATTITUDE(self, m, t):
        vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        if not _finite(*vals) or max(abs(v) for v in vals[:3]) > 2 * math.pi + 0.1 or max(
            abs(v) for v in vals[3:]
        ) > _MAX_RATE_RAD_S:
            return False
        self._att.push(t, vals)
        R = euler_to_R(m.roll, m.pitch, m.yaw)
        self._bump(t, attitude_t_s=self._stamp(t), roll_rad=m.roll, pitch_rad=m.pitch, yaw_rad=m.yaw,
                   R_ned_body=R, rates_rad_s=np.array(vals[3:]))
        return True

    def _gyro_sample(self, src: str, t: float, g) -> bool:
        if not _finite(*g) or max(abs(v) for v in g) > _MAX_RATE_RAD_S:
            return False
        self._gyro[src].push(t, g)
        self._bump(t, gyro_t_s=self._stamp(t), gyro_rad_s=np.array(g, dtype=np.float64))
        return True

    def _on_HIGHRES_IMU(self, m, t):
        return self._gyro_sample("highres_imu", t, (m.xgyro, m.ygyro, m.zgyro))

    def _on_SCALED_IMU(self, m, t):
        # SCALED_IMU gyro is in mrad/s (int16).
        return self._gyro_sample("scaled_imu", t, (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3))

    def _on_LOCAL_POSITION_NED(self, m, t):
        vals = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        if not _finite(*vals) or max(abs(v) for v in vals[:3]) > _MAX_POS_M or max(
            abs(v) for v in vals[3:]
        ) > _MAX_VEL_M_S:
            return False
        self._pos.push(t, vals)
        self._bump(t, position_t_s=self._stamp(t), p_ned_m=np.array(vals[:3]), v_ned_m_s=np.array(vals[3:]))
        return True

    def _on_GLOBAL_POSITION_INT(self, m, t):
        lat, lon = m.lat * 1e-7, m.lon * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (m.lat == 0 and m.lon == 0):
            return False  # (0, 0) is what autopilots send before they have a position
        self._bump(t, global_t_s=self._stamp(t), lat_deg=lat, lon_deg=lon, alt_amsl_m=m.alt * 1e-3,
                   relative_alt_m=m.relative_alt * 1e-3)
        return True

    def _on_DISTANCE_SENSOR(self, m, t):
        if m.orientation != 25:  # MAV_SENSOR_ROTATION_PITCH_270: looking down
            return True
        if m.max_distance <= m.min_distance:
            return False
        d_cm = m.current_distance
        in_range = m.min_distance <= d_cm <= m.max_distance and getattr(m, "signal_quality", 0) != 1
        self._bump(t, range_t_s=self._stamp(t), range_down_m=(d_cm * 0.01 if in_range else None))
        return True

    # -- look-ups -----------------------------------------------------------------------------
    def _active_gyro(self) -> tuple[_Ring | None, str]:
        if self.gyro_source == "attitude":
            return None, "attitude"
        if self.gyro_source in self._gyro:
            return self._gyro[self.gyro_source], self.gyro_source
        for src in ("highres_imu", "scaled_imu"):
            if self._gyro[src].n >= 2:
                return self._gyro[src], src
        return None, "attitude"

    @property
    def gyro_source_used(self) -> str:
        """Which stream :meth:`gyro_at` reads now ("highres_imu", "scaled_imu" or "attitude")."""
        return self._active_gyro()[1]

    def _gyro_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        ring, _ = self._active_gyro()
        if ring is None:
            t, x = self._att.ordered()
            return t, x[:, 3:]
        return ring.ordered()

    def _covers(self, t: np.ndarray, r: float) -> str:
        if len(t) < 2:
            return "fewer than 2 samples buffered"
        if r < t[0]:
            return f"{t[0] - r:.3f} s before the oldest buffered sample"
        if r > t[-1] + self.max_extrapolation_s:
            return f"{r - t[-1]:.3f} s after the newest sample"
        return ""

    def gyro_at(self, t_local_s: float) -> np.ndarray | None:
        """Body rates (3,) rad/s FRD at local time ``t_local_s`` (linear interpolation), or None
        when no sample brackets that time (older than the buffer, or newer than the newest
        sample by more than ``max_extrapolation_s``)."""
        if not self.clock.valid:
            return None
        t, x = self._gyro_arrays()
        r = self.clock.to_remote(t_local_s)
        if self._covers(t, r):
            return None
        return np.array([np.interp(r, t, x[:, k]) for k in range(3)])

    def gyro_samples(self, t0_local_s: float, t1_local_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Gyro samples covering ``[t0, t1]`` (local s), with one sample beyond each end when
        there is one, for :func:`mav_ssl.flow.gyro.integrate_rates` / ``GyroBuffer``.

        Returns ``(t_local_s (M,), rates_rad_s (M, 3))``; empty arrays if nothing is buffered.
        """
        if not self.clock.valid:
            return np.zeros(0), np.zeros((0, 3))
        t, x = self._gyro_arrays()
        r0, r1 = self.clock.to_remote(t0_local_s), self.clock.to_remote(t1_local_s)
        i0 = max(int(np.searchsorted(t, r0, side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(t, r1, side="left")) + 1, len(t))
        return np.asarray(self.clock.to_local(t[i0:i1])), x[i0:i1].copy()

    def pose_at(self, t_local_s: float) -> Pose:
        """Position and attitude interpolated at local time ``t_local_s``.

        Attitude: geodesic (SLERP) between the two ATTITUDE samples around the time; position:
        LOCAL_POSITION_NED linearly interpolated, or carried forward with its velocity for at
        most ``max_extrapolation_s`` past the newest sample.
        """
        nan3 = np.full(3, np.nan)
        if not self.clock.valid:
            return Pose(float(t_local_s), nan3, np.full((3, 3), np.nan), nan3, False, "no telemetry yet")
        r = self.clock.to_remote(t_local_s)
        ta, xa = self._att.ordered()
        tp, xp = self._pos.ordered()
        why = self._covers(ta, r)
        if why:
            return Pose(float(t_local_s), nan3, np.full((3, 3), np.nan), nan3, False, "attitude: " + why)
        why = self._covers(tp, r)
        if why:
            return Pose(float(t_local_s), nan3, np.full((3, 3), np.nan), nan3, False, "position: " + why)
        R = _slerp_attitude(ta, xa[:, :3], r)
        if r <= tp[-1]:
            p = np.array([np.interp(r, tp, xp[:, k]) for k in range(3)])
            v = np.array([np.interp(r, tp, xp[:, k]) for k in range(3, 6)])
        else:
            v = xp[-1, 3:].copy()
            p = xp[-1, :3] + v * (r - tp[-1])
        return Pose(float(t_local_s), p, R, v, True)


def _slerp_attitude(t: np.ndarray, euler: np.ndarray, r: float) -> np.ndarray:
    """R_ned_body at autopilot time ``r`` between the bracketing ZYX Euler samples."""
    j = int(np.searchsorted(t, r, side="right"))
    if j >= len(t):
        return euler_to_R(*euler[-1])
    j = max(j, 1)
    R0, R1 = euler_to_R(*euler[j - 1]), euler_to_R(*euler[j])
    u = (r - t[j - 1]) / (t[j] - t[j - 1])
    return R0 @ so3_exp(u * so3_log(R0.T @ R1))
