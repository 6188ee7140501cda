"""Decisions out: the module's requests to the autopilot as typed calls.

:class:`Bridge` is what the vision loop talks to. It owns a :class:`~firmware_bridge.link.MavLink`
and turns a decision — relocate, land at a target, abort, report status — into the autopilot's own
commands, following the profile of the autopilot it found:

ArduPilot Copter
    relocate: GUIDED (MAV_CMD_DO_SET_MODE) + SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED,
    confirmed by the POSITION_TARGET_LOCAL_NED Copter reports back (SET_POSITION_TARGET has no ACK).
    land_at: stream LANDING_TARGET (position_valid=1, MAV_FRAME_BODY_FRD, x/y/z and distance in m)
    at ``landing_target_hz`` of the autopilot's time; reposition over the target first when the
    target is far or precision landing is off; then MAV_CMD_NAV_LAND (Copter switches to LAND where
    it is; it ignores the command's lat/lon). Precision landing needs PLND_ENABLED=1, PLND_TYPE=1,
    which Copter reads at boot: :meth:`Bridge.prepare_precision_landing` sets them and reboots —
    only a disarmed vehicle; in the air it says so and the landing goes without precision.
    abort: BRAKE (or LOITER).

PX4
    relocate: MAV_CMD_DO_REPOSITION (COMMAND_INT, MAV_FRAME_GLOBAL, AMSL altitude; PX4 flies it in
    Hold). land_at: LANDING_TARGET with the absolute target in MAV_FRAME_LOCAL_NED, then the
    Precision Land mode (MAV_CMD_DO_SET_MODE AUTO.PRECLAND: PX4 acts on MAV_CMD_NAV_LAND's precision
    parameter only inside missions). abort: AUTO.LOITER.

Every command waits for its COMMAND_ACK (bounded retries) and the call returns a
:class:`~firmware_bridge.errors.CommandResult`; every decision is also announced to the pilot
with a STATUSTEXT. A lost link makes every call return ``LINK_LOST`` without sending.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .errors import CommandResult, CommandStatus
from .geo import offset_latlon
from .link import MavLink
from .profiles import ArduPilotProfile, PX4Profile

__all__ = ["Bridge", "ConnectResult", "LandingStatus", "PrecLandStatus", "StreamStatus"]

log = logging.getLogger("firmware_bridge")
M = mavlink

#: SET_POSITION_TARGET_LOCAL_NED type_mask: use x/y/z and yaw, ignore velocity, acceleration, yaw rate.
TYPE_MASK_POS_YAW = (
    M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

#: NAMED_VALUE_FLOAT names (at most 10 characters).
STATUS_NAMES = {"flow_roughness": "flow_rough", "appearance_roughness": "app_rough", "entropy": "entropy"}


@dataclass(frozen=True)
class StreamStatus:
    """One requested telemetry stream: what was asked and what arrives."""

    name: str
    requested_hz: float
    accepted: bool | None  # the autopilot's answer to MAV_CMD_SET_MESSAGE_INTERVAL (None: not yet)
    rate_hz: float  # measured, per second of autopilot time
    required: bool
    message: str = ""

    @property
    def arriving(self) -> bool:
        return self.rate_hz > 0


@dataclass(frozen=True)
class PrecLandStatus:
    """Whether the autopilot can precision-land on our LANDING_TARGET messages."""

    usable: bool | None  # None: not known (parameters not read)
    params: dict = field(default_factory=dict)
    needs_reboot: bool = False
    message: str = ""


@dataclass(frozen=True)
class ConnectResult:
    """What :meth:`Bridge.connect` found."""

    ok: bool
    autopilot: str | None
    message: str
    streams: tuple[StreamStatus, ...] = ()
    precland: PrecLandStatus | None = None

    def __bool__(self) -> bool:
        return self.ok


@dataclass(frozen=True, eq=False)
class LandingStatus:
    """Progress of :meth:`Bridge.land_at`.

    ``phase``: idle, repositioning, descending, landed, aborted, failed. ``precision``: True once
    the autopilot reported it follows the target ("PrecLand: Init Complete" on ArduPilot, the
    AUTO.PRECLAND mode on PX4), False if it reported it will not, None while unknown.
    """

    phase: str = "idle"
    target_ned_m: np.ndarray | None = None
    precision: bool | None = None
    result: CommandResult | None = None
    message: str = ""
    n_targets_sent: int = 0
    n_targets_late: int = 0  # gaps longer than 0.1 s of autopilot time (below ArduPilot's 10 Hz)


class Bridge:
    """The module's MAVLink bridge to ArduPilot Copter or PX4.

    Parameters
    ----------
    conn : connection string or an existing :class:`MavLink`.
    landing_target_hz : LANDING_TARGET rate during a landing, in Hz of the *autopilot's* time
        (ArduPilot wants >= 10; under a SITL speed-up the bridge sends proportionally faster).
        Call :meth:`poll` at least this often (in local time) or the rate cannot be kept.
    status_hz : cap on NAMED_VALUE_FLOAT sends per name.
    reposition_if_farther_m : ``land_at(reposition="auto")`` flies over the target first when it
        is farther than this horizontally (or precision landing is not usable).
    arrive_tolerance_m : horizontal distance that counts as "over the target".
    stream_rates_hz, abort_mode, and the MavLink keyword arguments (``source_component``,
    ``silent_timeout_s``, ``ack_timeout_s``, ``retries``, ``heartbeat_hz``, ...) pass through.
    """

    def __init__(
        self,
        conn: str | MavLink,
        *,
        landing_target_hz: float = 20.0,
        status_hz: float = 5.0,
        reposition_if_farther_m: float = 2.0,
        arrive_tolerance_m: float = 0.3,
        stream_rates_hz: dict | None = None,
        abort_mode: str | None = None,
        **link_kw,
    ):
        if not (landing_target_hz >= 1 and status_hz > 0 and reposition_if_farther_m >= 0
                and arrive_tolerance_m > 0):
            raise ValueError(
                f"need landing_target_hz >= 1, status_hz > 0, reposition_if_farther_m >= 0, "
                f"arrive_tolerance_m > 0; got {landing_target_hz}, {status_hz}, {reposition_if_farther_m}, "
                f"{arrive_tolerance_m}"
            )
        profile_kw = {}
        if stream_rates_hz:
            profile_kw["stream_rates_hz"] = stream_rates_hz
        if abort_mode:
            profile_kw["abort_mode"] = abort_mode
        if isinstance(conn, MavLink):
            self.link = conn
            self.link.profile_kw.update(profile_kw)
        else:
            self.link = MavLink(conn, profile_kw=profile_kw, **link_kw)
        self.landing_target_hz = float(landing_target_hz)
        self.status_period_s = 1.0 / status_hz
        self.reposition_if_farther_m = float(reposition_if_farther_m)
        self.arrive_tolerance_m = float(arrive_tolerance_m)
        self.landing = LandingStatus()
        self.precland = PrecLandStatus(None)
        self._target_ned: np.ndarray | None = None
        self._next_target_s = -math.inf
        self._last_target_s: float | None = None
        self._landing_job = None
        self._streams_job = None
        self._stream_results: dict[str, tuple[str, CommandResult | None]] = {}
        self._arrivals: dict[str, list[float]] = {}
        self._status_sent_s: dict[str, float] = {}
        self._plnd_set_this_boot = False
        self._first_result: CommandResult | None = None
        self.link.add_ticker(self._landing_target_tick)
        self.link.subscribe(self._on_message)
        self.link.on_recovered(self._on_recovered)

    # -- plumbing -------------------------------------------------------------------------------
    @property
    def state(self):
        """The latest :class:`~firmware_bridge.telemetry.VehicleState`."""
        return self.link.state

    @property
    def telemetry(self):
        """Time-indexed look-ups: ``gyro_at(t)``, ``gyro_samples(t0, t1)``, ``pose_at(t)``."""
        return self.link.telemetry

    @property
    def profile(self):
        return self.link.profile

    def poll(self, timeout_s: float = 0.0) -> int:
        """Drain the link and send what is due; call once per frame."""
        return self.link.poll(timeout_s)

    def wait_until(self, predicate, timeout_s: float) -> bool:
        return self.link.wait_until(predicate, timeout_s)

    def close(self) -> None:
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _remote_s_to_local(self, remote_s: float) -> float:
        """Local duration of ``remote_s`` seconds of autopilot time."""
        return remote_s / max(self.link.clock.rate, 1e-3)

    def _on_message(self, msg, t_rx: float) -> None:
        name = msg.get_type()
        arr = self._arrivals.setdefault(name, [])
        arr.append(t_rx)
        if len(arr) > 400:
            del arr[:200]
        if name == "STATUSTEXT" and self.landing.phase not in ("idle",):
            text = self.link.statustexts[-1].text if self.link.statustexts else ""
            if text.startswith("PrecLand: Init Complete"):
                self.landing = replace(self.landing, precision=True)
            elif text.startswith("Plnd: Frame not supported"):
                self.landing = replace(self.landing, precision=False, message=text)
        elif name == "HEARTBEAT" and isinstance(self.profile, PX4Profile) and self.landing.phase == "descending":
            if self.state.mode == "AUTO.PRECLAND":
                self.landing = replace(self.landing, precision=True)

    def _on_recovered(self, rebooted: bool) -> None:
        if rebooted:
            self._plnd_set_this_boot = False
            if self.precland.needs_reboot:
                self.precland = replace(self.precland, needs_reboot=False, usable=None,
                                        message="rebooted; parameters to be checked again")
        if self._streams_job is None or self._streams_job.done:
            self._streams_job = self.link.start(self._request_streams_job(), "request streams")

    # -- streams --------------------------------------------------------------------------------
    def _request_streams_job(self):
        prof = self.profile
        for req in prof.streams:
            result = None
            for name in req.names:
                interval_us = 1e6 / req.rate_hz
                result = yield from self.link.command_job(
                    M.MAV_CMD_SET_MESSAGE_INTERVAL, (prof.msg_id(name), interval_us, 0, 0, 0, 0, 0))
                self._stream_results[req.name] = (name, result)
                if result.accepted or result.status in (CommandStatus.LINK_LOST, CommandStatus.TIMEOUT):
                    break
            if result is not None and result.status is CommandStatus.LINK_LOST:
                return False
        return True

    def stream_status(self, window_s: float = 2.0) -> tuple[StreamStatus, ...]:
        """Requested streams, whether the autopilot accepted them, and their measured rate (Hz of
        autopilot time) over the last ``window_s`` local seconds."""
        prof = self.profile
        if prof is None:
            return ()
        now = self.link.now()
        out = []
        for req in prof.streams:
            name, res = self._stream_results.get(req.name, (req.name, None))
            recent = [t for t in self._arrivals.get(name, []) if t > now - window_s]
            rate = 0.0
            if len(recent) >= 2 and recent[-1] - recent[0] > 0.2 and self.link.clock.valid:
                # Arrivals per local second, over the span they cover, in autopilot seconds.
                rate = (len(recent) - 1) / (recent[-1] - recent[0]) / max(self.link.clock.rate, 1e-3)
            msg = "" if res is None else res.message
            out.append(StreamStatus(name, req.rate_hz, None if res is None else res.accepted, rate, req.required, msg))
        return tuple(out)

    # -- connect ---------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 30.0, *, streams_timeout_s: float = 10.0,
                require_position: bool = False) -> ConnectResult:
        """Wait for the autopilot's heartbeat, request the streams and check they arrive, and (on
        ArduPilot) read the precision-landing parameters.

        ``require_position``: also wait for LOCAL_POSITION_NED (an ArduPilot EKF sends it only once
        it has an origin, tens of seconds after boot).
        """
        if not self.link.wait_until(lambda: self.link.link_ok, timeout_s):
            why = self.link.lost_reason
            rejected = [e.text for e in self.link.events if e.kind == "rejected"]
            return ConnectResult(False, None, f"no autopilot on {self.link.conn}: {rejected[-1] if rejected else why}")
        self.link.wait_until(lambda: self._streams_job is not None and self._streams_job.done, streams_timeout_s)

        def arrived():
            need = {s.name for s in self.stream_status(window_s=5.0) if s.required and s.accepted}
            if not require_position:
                need -= {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"}
            got = {n for n, a in self._arrivals.items() if a}
            return need <= got

        self.link.wait_until(arrived, streams_timeout_s)
        # Rates are per second of autopilot time: wait until the clock mapping knows the speed-up.
        self.link.wait_until(lambda: self.link.clock.rate_known, streams_timeout_s)
        self.link.wait_until(lambda: False, 0.3)
        streams = self.stream_status(window_s=5.0)
        missing = [s.name for s in streams if s.required and not s.arriving
                   and (require_position or s.name not in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"))]
        pl = self.check_precision_landing()
        name = self.profile.name
        ok = not missing and "ATTITUDE" not in missing
        msg = f"{name} on {self.link.conn}" + (f"; streams not arriving: {', '.join(missing)}" if missing else "")
        return ConnectResult(ok, name, msg, streams, pl)

    # -- precision landing parameters -------------------------------------------------------------
    def check_precision_landing(self) -> PrecLandStatus:
        """Read the parameters precision landing needs and say whether it is usable now."""
        prof = self.profile
        if prof is None or not self.link.link_ok:
            return self.precland
        if not prof.precland_params:
            self.precland = PrecLandStatus(True, {}, False, f"{prof.name}: no parameters needed")
            return self.precland
        values, bad = {}, []
        for name, want in prof.precland_params.items():
            r = self.link.param_get(name)
            values[name] = r.value
            if not r.ok:
                self.precland = PrecLandStatus(None, values, False, r.message)
                return self.precland
            if r.value != want:
                bad.append(f"{name}={r.value:g} (needs {want:g})")
                # ArduPilot hides the rest of the PLND_ group while PLND_ENABLED is 0: stop here.
                break
        if bad:
            self.precland = PrecLandStatus(False, values, False, "precision landing off: " + ", ".join(bad))
        elif self._plnd_set_this_boot and prof.precland_params_need_reboot:
            self.precland = PrecLandStatus(False, values, True, "parameters set; the autopilot needs a reboot")
        else:
            self.precland = PrecLandStatus(True, values, False, "precision landing parameters set")
        return self.precland

    def prepare_precision_landing(self, *, allow_reboot: bool = True, reboot_timeout_s: float = 60.0) -> PrecLandStatus:
        """Make precision landing usable: set the parameters (read back), and reboot the autopilot
        if it reads them only at boot. Never reboots an armed vehicle: then it says so (STATUSTEXT)
        and a landing goes without precision."""
        st = self.check_precision_landing()
        prof = self.profile
        if st.usable or prof is None or not prof.precland_params:
            return st
        if self.state.armed:
            text = "PLND off; no reboot in flight: landing w/o precision"
            self.announce(text, M.MAV_SEVERITY_WARNING)
            self.precland = replace(st, usable=False, message=text)
            return self.precland
        values = {}
        for name, want in prof.precland_params.items():
            r = self.link.param_set(name, want)
            values[name] = r.value
            if not r.ok:
                self.precland = PrecLandStatus(False, values, False, r.message)
                return self.precland
        self._plnd_set_this_boot = True
        if not prof.precland_params_need_reboot:
            return self.check_precision_landing()
        self.precland = PrecLandStatus(False, values, True, "parameters set; the autopilot needs a reboot")
        if not allow_reboot:
            return self.precland
        boots = self.state.boot_count
        r = self.link.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1, 0, 0, 0, 0, 0, 0))
        if not r.accepted:
            self.precland = replace(self.precland, message=f"reboot refused: {r.message}")
            return self.precland
        self.announce("rebooting autopilot for precision landing")
        ok = self.link.wait_until(lambda: self.state.boot_count > boots and self.link.link_ok, reboot_timeout_s)
        if not ok:
            self.precland = replace(self.precland, message=f"autopilot did not come back within {reboot_timeout_s} s")
            return self.precland
        self.link.wait_until(lambda: self._streams_job is not None and self._streams_job.done, 10.0)
        return self.check_precision_landing()

    # -- simple commands ---------------------------------------------------------------------------
    def _set_mode_job(self, mode: str):
        prof = self.profile
        if prof is None:
            return CommandResult(f"set mode {mode}", CommandStatus.NOT_SENT, message="no autopilot heard yet")
        params = prof.set_mode_params(mode)
        r = yield from self.link.command_job(M.MAV_CMD_DO_SET_MODE, params)
        return replace(r, name=f"set mode {mode}", message=r.message.replace("MAV_CMD_DO_SET_MODE", f"set mode {mode}"))

    def set_mode(self, mode: str) -> CommandResult:
        """Switch flight mode by name (the profile's names: "GUIDED", "AUTO.LOITER", ...)."""
        return self.link.run(self._set_mode_job(mode), f"set mode {mode}")

    def arm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM; ``force`` skips the autopilot's pre-arm checks (21196)."""
        return self.link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 21196 if force else 0, 0, 0, 0, 0, 0))

    def disarm(self, *, force: bool = False) -> CommandResult:
        return self.link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196 if force else 0, 0, 0, 0, 0, 0))

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (ArduPilot: in GUIDED, armed; PX4: the
        command's altitude is AMSL, computed here from GLOBAL_POSITION_INT)."""
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"takeoff altitude must be a finite number > 0 m, got {altitude_m!r}")
        if isinstance(self.profile, PX4Profile):
            st = self.state
            if st.alt_amsl_m is None or st.relative_alt_m is None:
                return CommandResult("MAV_CMD_NAV_TAKEOFF", CommandStatus.NOT_SENT,
                                     message="takeoff not sent: no GLOBAL_POSITION_INT yet (PX4 takes AMSL)")
            amsl = st.alt_amsl_m - st.relative_alt_m + altitude_m
            return self.link.command(M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, amsl))
        return self.link.command(M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, altitude_m))

    def arm_and_takeoff(self, altitude_m: float) -> CommandResult:
        """Guided mode (ArduPilot), arm, take off; the first refusal is returned."""
        steps = []
        if isinstance(self.profile, ArduPilotProfile) and self.state.mode != "GUIDED":
            steps.append(self.set_mode("GUIDED"))
            if not steps[-1]:
                return replace(steps[-1], steps=tuple(steps))
        steps.append(self.arm())
        if not steps[-1]:
            return replace(steps[-1], steps=tuple(steps))
        steps.append(self.takeoff(altitude_m))
        return replace(steps[-1], steps=tuple(steps))

    # -- decisions -----------------------------------------------------------------------------------
    def _fresh_position(self):
        st = self.state
        if st.p_ned_m is None or st.R_ned_body is None:
            return None, "no LOCAL_POSITION_NED/ATTITUDE yet"
        return st, ""

    def _relocate_job(self, target: np.ndarray, yaw_rad: float | None):
        prof = self.profile
        st, why = self._fresh_position()
        if st is None:
            return CommandResult("relocate", CommandStatus.NOT_SENT, message=f"relocate not sent: {why}")
        if isinstance(prof, PX4Profile):
            return (yield from self._reposition_px4_job(target, yaw_rad))
        steps = []
        if st.mode != prof.guided_mode:
            r = yield from self._set_mode_job(prof.guided_mode)
            steps.append(r)
            if not r.accepted:
                return replace(r, name="relocate", steps=tuple(steps),
                               message=f"relocate: could not enter {prof.guided_mode}: {r.message}")
        yaw = self.state.yaw_rad if yaw_rad is None else float(yaw_rad)
        ap = self.link.autopilot
        fed = any(self._arrivals.get("POSITION_TARGET_LOCAL_NED", []))
        timeout = max(self.link.ack_timeout_s, self._remote_s_to_local(1.0))
        for attempt in range(self.link.retries + 1):
            t_send = self.link.now()
            msg = self.link.mav.set_position_target_local_ned_encode(
                int((t_send - self.link.t0_s) * 1000) & 0xFFFFFFFF, ap.system_id, ap.component_id,
                M.MAV_FRAME_LOCAL_NED, TYPE_MASK_POS_YAW, *map(float, target), 0, 0, 0, 0, 0, 0, yaw, 0)
            if not self.link.send(msg):
                return CommandResult("relocate", CommandStatus.LINK_LOST, attempts=attempt,
                                     message=f"relocate: link lost ({self.link.lost_reason})", steps=tuple(steps))
            deadline = t_send + timeout
            while self.link.now() < deadline:
                pt = self.link.position_target
                if pt is not None and pt[0] > t_send:
                    m = pt[1]
                    if np.allclose([m.x, m.y, m.z], target, atol=0.05):
                        return CommandResult("relocate", CommandStatus.ACCEPTED, attempts=attempt + 1,
                                             message=f"relocate to {_fmt(target)} accepted (position target confirmed)",
                                             steps=tuple(steps))
                if not self.link.link_ok:
                    return CommandResult("relocate", CommandStatus.LINK_LOST, attempts=attempt + 1,
                                         message="relocate: link lost", steps=tuple(steps))
                yield deadline
            if not fed and not any(self._arrivals.get("POSITION_TARGET_LOCAL_NED", [])):
                # This autopilot never reports its target: one send is all we can do; say so.
                return CommandResult("relocate", CommandStatus.ACCEPTED, attempts=attempt + 1, steps=tuple(steps),
                                     message=f"relocate to {_fmt(target)} sent; unconfirmed "
                                             "(no POSITION_TARGET_LOCAL_NED)")
        return CommandResult("relocate", CommandStatus.TIMEOUT, attempts=self.link.retries + 1, steps=tuple(steps),
                             message=f"relocate: the autopilot's position target never became {_fmt(target)}")

    def _reposition_px4_job(self, target: np.ndarray, yaw_rad: float | None):
        st = self.state
        if st.lat_deg is None or st.p_ned_m is None:
            return CommandResult("relocate", CommandStatus.NOT_SENT,
                                 message="relocate not sent: PX4 repositions in lat/lon; no GLOBAL_POSITION_INT yet")
        dn, de = float(target[0] - st.p_ned_m[0]), float(target[1] - st.p_ned_m[1])
        lat, lon = offset_latlon(st.lat_deg, st.lon_deg, dn, de)
        alt = st.alt_amsl_m - float(target[2] - st.p_ned_m[2])
        yaw = math.nan if yaw_rad is None else math.degrees(yaw_rad)
        r = yield from self.link.command_job(
            M.MAV_CMD_DO_REPOSITION,
            (-1, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, yaw, round(lat * 1e7), round(lon * 1e7), alt),
            as_int=True, frame=M.MAV_FRAME_GLOBAL)
        text = r.message.replace("MAV_CMD_DO_REPOSITION", f"relocate to {_fmt(target)}")
        return replace(r, name="relocate", message=text)

    def relocate(self, north_m: float, east_m: float, down_m: float, *, yaw_rad: float | None = None) -> CommandResult:
        """Fly to the local NED point (m, EKF origin) and hold there. Returns once the autopilot
        accepted (not once it arrived: watch ``state.p_ned_m``)."""
        target = _finite3(north_m, east_m, down_m, "relocate")
        self.announce(f"relocate N{target[0]:.1f} E{target[1]:.1f} D{target[2]:.1f}")
        return self.link.run(self._relocate_job(target, yaw_rad), "relocate")

    def _precland_usable(self) -> bool:
        return bool(self.precland.usable)

    def _ground_down_m(self, north_m: float, east_m: float) -> float:
        """Best guess of the ground's NED down under the vehicle: rangefinder if in range, else the
        EKF origin's level (LOCAL_POSITION_NED starts on the ground at boot)."""
        st = self.state
        if st.range_down_m is not None and st.p_ned_m is not None and st.R_ned_body is not None:
            return float(st.p_ned_m[2] + st.range_down_m * st.R_ned_body[2, 2])
        return 0.0

    def land_at(self, north_m: float, east_m: float, down_m: float | None = None, *,
                reposition: str = "auto", timeout_s: float = 30.0) -> CommandResult:
        """Precision-land on the local NED point (m). ``down_m`` None: the ground under the vehicle.

        ``reposition``: "auto" flies over the target first when it is farther than
        ``reposition_if_farther_m`` or precision landing is not usable; "always"; "never" (land
        from here, sliding onto the target only if the autopilot precision-lands).

        The LANDING_TARGET stream starts now and runs in :meth:`poll` until touchdown, abort or
        failure. Returns the result of the first command of the sequence (relocate, or the land
        command); later steps report in :attr:`landing`.
        """
        if reposition not in ("auto", "always", "never"):
            raise ValueError(f"reposition must be auto/always/never, got {reposition!r}")
        d = self._ground_down_m(north_m, east_m) if down_m is None else down_m
        target = _finite3(north_m, east_m, d, "land_at")
        not_ready = self.link._not_ready("land_at")
        if not_ready:
            return not_ready
        st, why = self._fresh_position()
        if st is None:
            return CommandResult("land_at", CommandStatus.NOT_SENT, message=f"land_at not sent: {why}")
        if not st.armed or st.landed_state == "ON_GROUND":
            return CommandResult("land_at", CommandStatus.NOT_SENT,
                                 message="land_at not sent: the vehicle is not flying")
        self.cancel_landing()
        usable = self._precland_usable()
        far = float(np.hypot(*(target[:2] - st.p_ned_m[:2]))) > self.reposition_if_farther_m
        repo = reposition == "always" or (reposition == "auto" and (far or not usable))
        if not usable and isinstance(self.profile, ArduPilotProfile):
            self.announce("PLND off: landing without precision", M.MAV_SEVERITY_WARNING)
        self.announce(f"land at N{target[0]:.1f} E{target[1]:.1f}" + (" (reposition)" if repo else ""))
        self._target_ned = target
        self._next_target_s = -math.inf
        self._last_target_s = None
        self._first_result = None
        self.landing = LandingStatus("repositioning" if repo else "descending", target, None if usable else False)
        self._landing_job = self.link.start(self._landing_sequence(target, repo), "land_at")
        self.link.wait_until(lambda: self._first_result is not None or self._landing_job.done, timeout_s)
        if self._first_result is None:
            return CommandResult("land_at", CommandStatus.TIMEOUT, message="land_at: no first result in time")
        return self._first_result

    def _landing_sequence(self, target: np.ndarray, repo: bool):
        prof = self.profile
        if repo:
            st = self.state
            r = yield from self._relocate_job(np.array([target[0], target[1], st.p_ned_m[2]]), None)
            self._first_result = r
            if not r.accepted:
                return self._landing_failed(r)
            end = self.link.now() + self._remote_s_to_local(60.0)
            while self.link.now() < end:
                st = self.state
                if not self.link.link_ok:
                    return self._landing_failed(CommandResult("land_at", CommandStatus.LINK_LOST, message="link lost"))
                if (np.hypot(*(st.p_ned_m[:2] - target[:2])) < self.arrive_tolerance_m
                        and np.hypot(*st.v_ned_m_s[:2]) < 0.3):
                    break
                yield self.link.now() + 0.05
        self.landing = replace(self.landing, phase="descending")
        mode = prof.precision_land_mode()
        if mode is not None:
            r = yield from self._set_mode_job(mode)
        else:
            # Copter lands where it is: lat/lon 0 are ignored; yaw NaN = keep heading.
            r = yield from self.link.command_job(M.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0))
        if self._first_result is None:
            self._first_result = r
        if not r.accepted:
            return self._landing_failed(r)
        self.landing = replace(self.landing, result=r)
        while True:
            st = self.state
            if not self.link.link_ok:
                return self._landing_failed(CommandResult("land_at", CommandStatus.LINK_LOST, message="link lost"))
            if st.landed_state == "ON_GROUND" or st.armed is False:
                self._target_ned = None
                self.landing = replace(self.landing, phase="landed", message="touched down")
                self.announce("landed")
                return r
            yield self.link.now() + 0.05

    def _landing_failed(self, r: CommandResult):
        self._target_ned = None
        self.landing = replace(self.landing, phase="failed", result=r, message=r.message)
        log.warning("landing failed: %s", r.message)
        return r

    def update_landing_target(self, north_m: float, east_m: float, down_m: float | None = None) -> None:
        """Move the target of the landing in progress (a better estimate from the vision loop)."""
        if self._target_ned is None:
            raise ValueError("update_landing_target: no landing in progress")
        d = self._target_ned[2] if down_m is None else down_m
        self._target_ned = _finite3(north_m, east_m, d, "update_landing_target")
        self.landing = replace(self.landing, target_ned_m=self._target_ned)

    def cancel_landing(self) -> None:
        """Stop the landing sequence and the LANDING_TARGET stream (no mode change)."""
        if self._landing_job is not None:
            self._landing_job.cancel()
            self._landing_job = None
        self._target_ned = None

    def abort(self, reason: str = "") -> CommandResult:
        """Stop: cancel a landing, stop the target stream, switch to the profile's abort mode."""
        self.cancel_landing()
        prof = self.profile
        if prof is None:
            return CommandResult("abort", CommandStatus.NOT_SENT, message="abort: no autopilot heard yet")
        self.announce(f"abort{': ' + reason if reason else ''}", M.MAV_SEVERITY_WARNING)
        r = self.set_mode(prof.abort_mode)
        if self.landing.phase != "idle":
            self.landing = replace(self.landing, phase="aborted", result=r, message=reason)
        return replace(r, name="abort")

    # -- LANDING_TARGET ------------------------------------------------------------------------------
    def landing_target_message(self, target_ned: np.ndarray):
        """The LANDING_TARGET this profile sends for ``target_ned`` from the latest pose, or None
        if the pose is too old to place the target (no message then)."""
        st = self.state
        clock = self.link.clock
        if st.p_ned_m is None or st.R_ned_body is None or not clock.valid:
            return None
        age_remote = clock.to_remote(self.link.now()) - clock.to_remote(max(st.position_t_s, st.attitude_t_s))
        if age_remote > 0.5:
            return None
        t_usec = int(max(clock.to_remote(self.link.now()), 0.0) * 1e6)
        rel_ned = np.asarray(target_ned, dtype=np.float64) - st.p_ned_m
        rel_b = st.R_ned_body.T @ rel_ned  # FRD
        dist = float(np.linalg.norm(rel_b))
        if dist <= 1e-3:
            return None
        ang_x = math.atan2(rel_b[1], rel_b[2])
        ang_y = math.atan2(-rel_b[0], rel_b[2])
        frame = self.profile.landing_target_frame
        xyz = rel_b if frame == M.MAV_FRAME_BODY_FRD else np.asarray(target_ned, dtype=np.float64)
        return self.link.mav.landing_target_encode(
            t_usec, 0, frame, ang_x, ang_y, dist, 0.0, 0.0, float(xyz[0]), float(xyz[1]), float(xyz[2]),
            (1.0, 0.0, 0.0, 0.0), M.LANDING_TARGET_TYPE_VISION_OTHER, 1)

    def _landing_target_tick(self, now: float):
        if self._target_ned is None or not self.link.link_ok or self.profile is None:
            return None
        if now < self._next_target_s:
            return self._next_target_s
        period = self._remote_s_to_local(1.0 / self.landing_target_hz)
        msg = self.landing_target_message(self._target_ned)
        if msg is not None and self.link.send(msg):
            late = self.landing.n_targets_late
            if self._last_target_s is not None and now - self._last_target_s > self._remote_s_to_local(0.1):
                late += 1
                if late == 1:
                    log.warning("LANDING_TARGET gap of %.0f ms of autopilot time (> 100 ms): call "
                                "Bridge.poll() more often", (now - self._last_target_s) * self.link.clock.rate * 1e3)
            self._last_target_s = now
            self.landing = replace(self.landing, n_targets_sent=self.landing.n_targets_sent + 1, n_targets_late=late)
        self._next_target_s = max(self._next_target_s + period, now)
        if self._next_target_s > now + period:
            self._next_target_s = now + period
        return self._next_target_s

    # -- status for the pilot --------------------------------------------------------------------------
    def send_status(self, *, flow_roughness: float | None = None, appearance_roughness: float | None = None,
                    entropy: float | None = None, **more: float) -> int:
        """NAMED_VALUE_FLOAT for each given value (rate-capped per name); returns how many went out.
        Extra values are sent under their own name (at most 10 characters)."""
        vals = {STATUS_NAMES["flow_roughness"]: flow_roughness,
                STATUS_NAMES["appearance_roughness"]: appearance_roughness,
                STATUS_NAMES["entropy"]: entropy}
        for k, v in more.items():
            if len(k) > 10:
                raise ValueError(f"NAMED_VALUE_FLOAT name {k!r} is longer than 10 characters")
            vals[k] = v
        now = self.link.now()
        n = 0
        for name, v in vals.items():
            if v is None or not math.isfinite(v):
                continue
            if now - self._status_sent_s.get(name, -math.inf) < self.status_period_s:
                continue
            ms = int((now - self.link.t0_s) * 1000) & 0xFFFFFFFF
            if self.link.send(self.link.mav.named_value_float_encode(ms, name.encode(), float(v))):
                self._status_sent_s[name] = now
                n += 1
        return n

    def announce(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> bool:
        """STATUSTEXT "SSL: <text>" for the pilot (split into MAVLink 2 chunks if long)."""
        full = ("SSL: " + text).encode("utf-8", "replace")
        log.info("announce: %s", full.decode())
        if len(full) <= 50:
            return self.link.send(self.link.mav.statustext_encode(severity, full))
        chunk_id = (int(time.monotonic() * 1000) % 65535) + 1
        ok = True
        for i in range(0, len(full), 50):
            ok &= self.link.send(self.link.mav.statustext_encode(severity, full[i:i + 50], chunk_id, i // 50))
        if len(full) % 50 == 0:
            ok &= self.link.send(self.link.mav.statustext_encode(severity, b"", chunk_id, len(full) // 50))
        return ok


def _finite3(n, e, d, what: str) -> np.ndarray:
    v = np.array([n, e, d], dtype=np.float64)
    if not np.all(np.isfinite(v)) or np.any(np.abs(v) > 1e5):
        raise ValueError(f"{what}: north/east/down must be finite metres within 100 km, got {[n, e, d]}")
    return v


def _fmt(p) -> str:
    return "N{:.2f} E{:.2f} D{:.2f}".format(*p)
