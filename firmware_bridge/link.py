"""The MAVLink link: transport, codec, heartbeat, autopilot detection, health, commands, params.

One thread. The vision loop calls :meth:`MavLink.poll` once per frame (or :meth:`MavLink.wait_until`
while it waits): it drains the socket without blocking, folds telemetry in, sends the heartbeat and
any periodic message that is due, resends commands whose acknowledgement is late, and notices a
silent link. Commands that wait (:meth:`MavLink.command`, :meth:`MavLink.param_set`) poll inside,
so telemetry, the heartbeat and a LANDING_TARGET stream keep flowing while they wait.

Multi-step operations are *jobs*: generators that ``yield`` the local time they next need to run
and ``return`` their result. :meth:`MavLink.start` runs one in the background of ``poll``;
:meth:`MavLink.run` runs one to completion. ``command_job`` / ``param_set_job`` are the building
blocks, so a decision is written as straight-line code (``r = yield from link.command_job(...)``).

Robustness rules (MAVLink is an open broadcast bus; anything may arrive):

- Only messages from the detected autopilot (its system and component id) change the state;
  COMMAND_ACKs must also name us (or nobody) as their target.
- Fields that are not finite or are absurd reject the message (counted, never folded in).
- A nonsensical timestamp is held apart by :class:`ClockSync`; only a consistent run of
  restarted timestamps counts as a reboot.
- Nothing the autopilot sends makes the bridge send a command on its own, except re-requesting
  the telemetry streams after the link came back or the autopilot rebooted.
- While the link is lost only HEARTBEAT goes out (the autopilot must still see us to answer on a
  UDP link); every command returns ``LINK_LOST`` without being sent.
"""
from __future__ import annotations

import logging
import math
import select
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable, Generator

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .clock import ClockSync
from .errors import CommandResult, CommandStatus, ParamResult, mav_cmd_name, mav_result_name
from .profiles import AutopilotProfile, profile_for_heartbeat
from .telemetry import Telemetry
from .transport import Transport, open_transport

__all__ = ["MavLink", "AutopilotInfo", "LinkEvent", "StatusText", "Job"]

log = logging.getLogger("firmware_bridge")
M = mavlink

#: MAV_TYPEs that are not autopilots (ground stations, companions, peripherals).
_NOT_AUTOPILOT_TYPES = {
    M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL, M.MAV_TYPE_ADSB,
    M.MAV_TYPE_CAMERA, M.MAV_TYPE_CHARGING_STATION, M.MAV_TYPE_FLARM, M.MAV_TYPE_SERVO,
    M.MAV_TYPE_ODID, M.MAV_TYPE_GENERIC,
}

Gen = Generator[float | None, None, object]


@dataclass(frozen=True)
class AutopilotInfo:
    """The autopilot this link talks to (from its first heartbeat)."""

    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int
    profile: AutopilotProfile


@dataclass(frozen=True)
class LinkEvent:
    """Something the link noticed: ``kind`` in connected / lost / recovered / reboot / rejected."""

    t_s: float
    kind: str
    text: str


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT from the autopilot (chunks reassembled)."""

    t_s: float
    severity: int
    text: str


class Job:
    """A generator run by the link's poll; ``done``, ``result`` once finished."""

    def __init__(self, gen: Gen, name: str):
        self.gen, self.name = gen, name
        self.done = False
        self.result: object = None
        self.wake_s: float | None = None

    def cancel(self) -> None:
        if not self.done:
            self.gen.close()
            self.done = True


class MavLink:
    """MAVLink 2 link to one autopilot.

    Parameters
    ----------
    conn : connection string (``tcp:HOST:PORT``, ``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
        ``/dev/ttyX,BAUD``) or an open :class:`Transport`.
    source_component : our component id (191, MAV_COMP_ID_ONBOARD_COMPUTER, by default).
    source_system : our system id; None (default) takes the autopilot's, as a component of the
        vehicle should (1 is used for heartbeats sent before the autopilot is heard).
    target_system : talk only to this system id (None: the first autopilot heard).
    heartbeat_hz : our HEARTBEAT rate (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID).
    silent_timeout_s : local seconds without any message from the autopilot after which the link
        is lost (also immediately when a TCP connection closes).
    ack_timeout_s, retries : per-attempt wait for a COMMAND_ACK and how many resends.
    time_fn : local monotonic clock (seconds).
    packet_hook : called as ``hook(t_s, direction, msg)`` for every message in ("in") and out
        ("out") — e.g. a flight-log writer.
    profile_kw : keyword arguments for the autopilot profile (``stream_rates_hz``, ``abort_mode``).
    """

    def __init__(
        self,
        conn: str | Transport,
        *,
        source_component: int = M.MAV_COMP_ID_ONBOARD_COMPUTER,
        source_system: int | None = None,
        target_system: int | None = None,
        heartbeat_hz: float = 1.0,
        silent_timeout_s: float = 2.0,
        ack_timeout_s: float = 1.0,
        retries: int = 2,
        baud: int | None = None,
        time_fn: Callable[[], float] = time.monotonic,
        packet_hook: Callable | None = None,
        gyro_source: str = "auto",
        profile_kw: dict | None = None,
        reconnect_interval_s: float = 0.5,
    ):
        if not 0 < source_component < 256:
            raise ValueError(f"source_component must be 1..255, got {source_component}")
        if source_system is not None and not 0 < source_system < 256:
            raise ValueError(f"source_system must be 1..255 or None, got {source_system}")
        if not heartbeat_hz > 0 or not silent_timeout_s > 0 or not ack_timeout_s > 0 or retries < 0:
            raise ValueError(
                f"need heartbeat_hz > 0, silent_timeout_s > 0, ack_timeout_s > 0, retries >= 0; got "
                f"{heartbeat_hz}, {silent_timeout_s}, {ack_timeout_s}, {retries}"
            )
        self.transport = conn if isinstance(conn, Transport) else open_transport(
            conn, baud=baud, reconnect_interval_s=reconnect_interval_s)
        self.conn = self.transport.description
        self.time = time_fn
        self.t0_s = time_fn()
        self.source_component = source_component
        self._fixed_system = source_system
        self.target_system = target_system
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.silent_timeout_s = float(silent_timeout_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.retries = int(retries)
        self.packet_hook = packet_hook
        self.profile_kw = dict(profile_kw or {})
        self.mav = M.MAVLink(None, source_system or 1, source_component)
        self.mav.robust_parsing = True
        self.clock = ClockSync()
        self.telemetry = Telemetry(self.clock, gyro_source=gyro_source)
        self.autopilot: AutopilotInfo | None = None
        self.link_ok = False
        self.lost_reason = "no heartbeat from an autopilot yet"
        self.events: deque[LinkEvent] = deque(maxlen=200)
        self.statustexts: deque[StatusText] = deque(maxlen=200)
        self.n_statustext = 0
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.sent_commands: Counter[str] = Counter()  # COMMAND_LONG/INT by MAV_CMD name
        self.ignored: Counter[str] = Counter()  # by reason
        self.suppressed: Counter[str] = Counter()  # not sent because the link was lost
        self.position_target: tuple[float, object] | None = None  # (t_local, POSITION_TARGET_LOCAL_NED)
        self._last_rx_s = -math.inf
        self._next_hb_s = -math.inf
        self._acks: dict[int, list] = {}
        self._param_values: dict[str, tuple[int, float, int, float]] = {}  # name -> (seq, raw, type, t)
        self._param_seq = 0
        self._chunks: dict[int, list[str]] = {}
        self._jobs: list[Job] = []
        self._tickers: list[Callable[[float], float | None]] = []
        self._ticker_due: list[float | None] = []
        self._subscribers: list[Callable] = []
        self._recovery_hooks: list[Callable[[bool], None]] = []
        self._pre_loss_remote_s: float | None = None
        self._awaiting_first_time = False
        self._in_poll = False
        self._closed = False

    # -- public state ---------------------------------------------------------------------------
    @property
    def state(self):
        """The latest :class:`~firmware_bridge.telemetry.VehicleState`."""
        return self.telemetry.state

    @property
    def profile(self) -> AutopilotProfile | None:
        return self.autopilot.profile if self.autopilot else None

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    def now(self) -> float:
        return self.time()

    def add_ticker(self, fn: Callable[[float], float | None]) -> None:
        """``fn(now_s) -> next_due_s | None`` is called on every poll (for periodic sends)."""
        self._tickers.append(fn)

    def subscribe(self, fn: Callable) -> None:
        """``fn(msg, t_local_s)`` for every message accepted from the autopilot."""
        self._subscribers.append(fn)

    def on_recovered(self, fn: Callable[[bool], None]) -> None:
        """``fn(rebooted)`` when the link comes up (again) or the autopilot rebooted."""
        self._recovery_hooks.append(fn)

    def _event(self, kind: str, text: str, level=logging.INFO) -> None:
        self.events.append(LinkEvent(self.now(), kind, text))
        log.log(level, "%s: %s", kind, text)

    # -- sending --------------------------------------------------------------------------------
    def send(self, msg, *, always: bool = False) -> bool:
        """Encode and send a pymavlink message; refused (False) while the link is lost unless
        ``always`` (used only for our HEARTBEAT)."""
        name = msg.get_type()
        if not always and not self.link_ok:
            self.suppressed[name] += 1
            return False
        buf = msg.pack(self.mav)
        ok = self.transport.send(buf)
        if ok:
            self.sent[name] += 1
            if self.packet_hook is not None:
                self.packet_hook(self.now(), "out", msg)
        return ok

    def _send_heartbeat(self) -> None:
        msg = self.mav.heartbeat_encode(
            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
        self.send(msg, always=True)

    # -- the poll -------------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> int:
        """Drain the link, update state, send what is due. Waits at most ``timeout_s`` for data
        (0: never blocks). Returns the number of messages handled."""
        if self._in_poll:
            raise RuntimeError("MavLink.poll re-entered (a job or callback called a blocking method)")
        self._in_poll = True
        try:
            return self._poll(timeout_s)
        finally:
            self._in_poll = False

    def _next_due(self, now: float) -> float:
        due = self._next_hb_s
        for j in self._jobs:
            if j.wake_s is not None:
                due = min(due, j.wake_s)
        for d in self._ticker_due:
            if d is not None:
                due = min(due, d)
        return due

    def _poll(self, timeout_s: float) -> int:
        now = self.now()
        self.transport.maintain(now)
        if timeout_s > 0:
            wait = max(0.0, min(timeout_s, self._next_due(now) - now))
            fd = self.transport.fileno()
            if fd is not None and wait > 0:
                try:
                    select.select([fd], [], [], wait)
                except (OSError, ValueError):  # fd closed under us: the transport will notice
                    time.sleep(min(wait, 0.01))
            elif wait > 0:
                time.sleep(min(wait, 0.05))
        n = 0
        data = self.transport.recv()
        if data:
            t_rx = self.now()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception as e:  # robust_parsing should prevent this; a codec bug must not kill the loop
                self.ignored["codec error"] += 1
                log.warning("MAVLink codec error on %d bytes: %s", len(data), e)
                msgs = []
            for msg in msgs:
                n += self._dispatch(msg, t_rx)
        now = self.now()
        self._check_health(now)
        if now >= self._next_hb_s:
            self._send_heartbeat()
            self._next_hb_s = max(self._next_hb_s + self.heartbeat_period_s, now)
        self._step_jobs()
        self._ticker_due = [fn(now) for fn in self._tickers]
        return n

    # -- receiving ------------------------------------------------------------------------------
    def _dispatch(self, msg, t_rx: float) -> int:
        name = msg.get_type()
        if name == "BAD_DATA":
            self.ignored["bad data"] += 1
            return 0
        if isinstance(msg, M.MAVLink_unknown):
            self.ignored["unknown message id"] += 1
            return 0
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.autopilot is None:
            if name == "HEARTBEAT":
                self._maybe_detect(msg, src)
            if self.autopilot is None:
                self.ignored["before autopilot detected"] += 1
                return 0
        ap = self.autopilot
        if src != (ap.system_id, ap.component_id):
            self.ignored["from another system/component"] += 1
            return 0
        if self.packet_hook is not None:
            self.packet_hook(t_rx, "in", msg)
        self.received[name] += 1
        self._last_rx_s = t_rx
        t_remote = self._stamp(msg, t_rx)
        if name == "HEARTBEAT":
            return self._on_heartbeat(msg, t_rx)
        if name == "COMMAND_ACK":
            self._on_ack(msg)
        elif name == "PARAM_VALUE":
            self._on_param_value(msg, t_rx)
        elif name == "STATUSTEXT":
            self._on_statustext(msg, t_rx)
        elif name == "POSITION_TARGET_LOCAL_NED":
            self.position_target = (t_rx, msg)
        ok = self.telemetry.handle(msg, t_remote)
        if not ok:
            self.ignored[f"nonsensical {name}"] += 1
            return 0
        for fn in self._subscribers:
            fn(msg, t_rx)
        return 1

    def _stamp(self, msg, t_rx: float) -> float | None:
        """Autopilot time of the message (s) if it carries a usable one, after ClockSync."""
        t = None
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            t = boot_ms * 1e-3
        else:
            usec = getattr(msg, "time_usec", None)
            # >1e15 us (31 years) is UNIX time, not time since boot: not this clock.
            if usec is not None and 0 < usec < 1e15:
                t = usec * 1e-6
        if t is None:
            return None
        verdict = self.clock.observe(t, t_rx)
        if verdict == "outlier":
            return None
        if self._awaiting_first_time:
            self._awaiting_first_time = False
            before = self._pre_loss_remote_s
            if before is not None and t < before - 1.0:
                self._note_reboot("autopilot clock restarted while the link was down")
        if verdict == "reset":
            self._note_reboot("autopilot clock restarted")
        return t

    def _note_reboot(self, why: str) -> None:
        self.telemetry.note_reboot()
        self._event("reboot", f"autopilot rebooted ({why})")
        for fn in self._recovery_hooks:
            fn(True)

    def _maybe_detect(self, hb, src) -> None:
        if hb.autopilot == M.MAV_AUTOPILOT_INVALID or hb.type in _NOT_AUTOPILOT_TYPES:
            return
        if self.target_system is not None and src[0] != self.target_system:
            return
        if src[0] == 0 or src[1] == 0:
            return
        try:
            profile = profile_for_heartbeat(hb.autopilot, hb.type, **self.profile_kw)
        except ValueError as e:
            self.ignored["unsupported autopilot"] += 1
            if not any(ev.kind == "rejected" for ev in self.events):
                self._event("rejected", f"system {src[0]} component {src[1]}: {e}", logging.WARNING)
            return
        self.autopilot = AutopilotInfo(src[0], src[1], hb.autopilot, hb.type, profile)
        if self._fixed_system is None:
            self.mav.srcSystem = src[0]
        self._event("connected", f"{profile.name} system {src[0]} component {src[1]} on {self.conn}")

    def _on_heartbeat(self, hb, t_rx: float) -> int:
        ap = self.autopilot
        if hb.autopilot != ap.autopilot:
            self.ignored["heartbeat with another autopilot type"] += 1
            return 0
        armed = bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = ap.profile.mode_name(hb.base_mode, hb.custom_mode)
        self.telemetry.set_mode(autopilot=ap.profile.name, armed=armed, mode=mode, custom_mode=hb.custom_mode)
        if not self.link_ok:
            first = self.lost_reason.startswith("no heartbeat")
            self.link_ok = True
            self.telemetry.set_link(True)
            if not first:
                self._event("recovered", f"link to {ap.profile.name} is back")
            self._awaiting_first_time = not first
            for fn in self._recovery_hooks:
                fn(False)
        for fn in self._subscribers:
            fn(hb, t_rx)
        return 1

    def _on_ack(self, ack) -> None:
        ts = getattr(ack, "target_system", 0)
        tc = getattr(ack, "target_component", 0)
        if ts not in (0, self.mav.srcSystem) or tc not in (0, self.source_component):
            self.ignored["COMMAND_ACK for someone else"] += 1
            return
        waiting = self._acks.get(ack.command)
        if waiting is None:
            self.ignored["COMMAND_ACK for no pending command"] += 1
            return
        waiting.append(ack)

    def _on_param_value(self, pv, t_rx: float) -> None:
        name = pv.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        name = name.rstrip("\0")
        if not name or not math.isfinite(pv.param_value):
            self.ignored["nonsensical PARAM_VALUE"] += 1
            return
        self._param_seq += 1
        self._param_values[name] = (self._param_seq, pv.param_value, pv.param_type, t_rx)

    def _on_statustext(self, st, t_rx: float) -> None:
        text = st.text if isinstance(st.text, str) else st.text.decode("utf-8", "replace")
        text = text.split("\0", 1)[0]
        sid = getattr(st, "id", 0)
        if sid:
            parts = self._chunks.setdefault(sid, [])
            parts.append(text)
            if len(text) == 50 and len(parts) < 20:
                return  # more chunks follow
            text = "".join(self._chunks.pop(sid))
        self.statustexts.append(StatusText(t_rx, st.severity, text))
        self.n_statustext += 1
        log.info("autopilot: %s", text)

    def statustexts_since(self, n: int) -> tuple[str, ...]:
        """Texts received after ``self.n_statustext`` was ``n``."""
        k = self.n_statustext - n
        if k <= 0:
            return ()
        return tuple(s.text for s in list(self.statustexts)[-k:])

    # -- health ---------------------------------------------------------------------------------
    def _check_health(self, now: float) -> None:
        if not self.link_ok:
            return
        why = ""
        if not self.transport.connected:
            why = f"transport down ({self.transport.last_error or 'disconnected'})"
        elif now - self._last_rx_s > self.silent_timeout_s:
            why = f"no message from the autopilot for {now - self._last_rx_s:.1f} s"
        if why:
            self.link_ok = False
            self.lost_reason = why
            self.telemetry.set_link(False)
            self._pre_loss_remote_s = self.clock.latest_remote_s
            self.clock.reset()
            self._event("lost", f"link lost: {why}; commands stop until it is back", logging.WARNING)

    # -- jobs -----------------------------------------------------------------------------------
    def start(self, gen: Gen, name: str = "job") -> Job:
        """Run generator ``gen`` in the background of :meth:`poll`."""
        job = Job(gen, name)
        self._jobs.append(job)
        self._step(job)
        return job

    def _step(self, job: Job) -> None:
        if job.done:
            return
        try:
            job.wake_s = next(job.gen)
        except StopIteration as stop:
            job.done, job.result = True, stop.value
        except Exception:
            job.done = True
            self._jobs = [j for j in self._jobs if j is not job]
            raise

    def _step_jobs(self) -> None:
        for job in list(self._jobs):
            self._step(job)
        self._jobs = [j for j in self._jobs if not j.done]

    def run(self, gen: Gen, name: str = "job", timeout_s: float = 600.0):
        """Run a job to completion while polling; returns its result."""
        if self._in_poll:
            raise RuntimeError(f"{name}: blocking call from inside poll (use 'yield from' in a job)")
        job = self.start(gen, name)
        deadline = self.now() + timeout_s
        while not job.done:
            if self.now() > deadline:
                job.cancel()
                raise RuntimeError(f"{name}: did not finish within {timeout_s} s (a job that never returns)")
            wake = job.wake_s if job.wake_s is not None else self.now() + 0.05
            self.poll(timeout_s=max(0.0, min(0.05, wake - self.now())))
        return job.result

    def sleep_job(self, duration_s: float) -> Gen:
        """Job step: wait ``duration_s`` local seconds (telemetry keeps flowing)."""
        end = self.now() + duration_s
        while self.now() < end:
            yield end

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Poll until ``predicate()`` is true or ``timeout_s`` passes; returns the predicate."""
        end = self.now() + timeout_s
        while True:
            if predicate():
                return True
            left = end - self.now()
            if left <= 0:
                return bool(predicate())
            self.poll(timeout_s=min(left, 0.05))

    # -- commands -------------------------------------------------------------------------------
    def _not_ready(self, name: str) -> CommandResult | None:
        if self.autopilot is None:
            return CommandResult(name, CommandStatus.NOT_SENT, message=f"{name} not sent: no autopilot heard yet")
        if not self.link_ok:
            return CommandResult(name, CommandStatus.LINK_LOST,
                                 message=f"{name} not sent: link lost ({self.lost_reason})")
        return None

    def command_job(
        self,
        command: int,
        params=(0, 0, 0, 0, 0, 0, 0),
        *,
        as_int: bool = False,
        frame: int = M.MAV_FRAME_GLOBAL,
        timeout_s: float | None = None,
        retries: int | None = None,
        in_progress_timeout_s: float = 10.0,
    ) -> Gen:
        """Job: send a COMMAND_LONG (or COMMAND_INT with ``as_int``; params 5/6 are then the
        integer x/y) and wait for its COMMAND_ACK, resending with ``confirmation`` counting up.
        Returns a :class:`CommandResult`."""
        name = mav_cmd_name(command)
        not_ready = self._not_ready(name)
        if not_ready:
            return not_ready
        if command in self._acks:
            return CommandResult(name, CommandStatus.NOT_SENT,
                                 message=f"{name} not sent: the same command is in flight")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        timeout_s = self.ack_timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        ap = self.autopilot
        self._acks[command] = []
        st0 = self.n_statustext
        attempts = 0
        try:
            for attempt in range(retries + 1):
                if as_int:
                    msg = self.mav.command_int_encode(
                        ap.system_id, ap.component_id, frame, command, 0, 0, p[0], p[1], p[2], p[3],
                        int(p[4]), int(p[5]), p[6])
                else:
                    msg = self.mav.command_long_encode(
                        ap.system_id, ap.component_id, command, min(attempt, 255), *p)
                if not self.send(msg):
                    return CommandResult(name, CommandStatus.LINK_LOST, attempts=attempts,
                                         message=f"{name}: link lost ({self.lost_reason})")
                self.sent_commands[name] += 1
                attempts += 1
                deadline = self.now() + timeout_s
                retry = False
                while not retry:
                    acks = self._acks[command]
                    if acks:
                        ack = acks.pop(0)
                        if ack.result == M.MAV_RESULT_IN_PROGRESS:
                            deadline = self.now() + in_progress_timeout_s
                            continue
                        if ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED and attempt < retries:
                            yield from self.sleep_job(min(0.5, timeout_s))
                            retry = True
                            continue
                        texts = self.statustexts_since(st0)
                        if ack.result == M.MAV_RESULT_ACCEPTED:
                            return CommandResult(name, CommandStatus.ACCEPTED, ack.result, attempts,
                                                 f"{name} accepted", texts)
                        why = f" — autopilot said: {' | '.join(texts)}" if texts else ""
                        res = CommandResult(name, CommandStatus.REJECTED, ack.result, attempts,
                                            f"{name} rejected by the autopilot: {mav_result_name(ack.result)}{why}",
                                            texts)
                        log.warning("%s", res.message)
                        return res
                    if not self.link_ok:
                        return CommandResult(name, CommandStatus.LINK_LOST, attempts=attempts,
                                             message=f"{name}: link lost waiting for the ACK ({self.lost_reason})")
                    if self.now() >= deadline:
                        retry = True
                        continue
                    yield deadline
            res = CommandResult(name, CommandStatus.TIMEOUT, attempts=attempts,
                                message=f"{name}: no COMMAND_ACK after {attempts} attempts of {timeout_s:.1f} s",
                                statustext=self.statustexts_since(st0))
            log.warning("%s", res.message)
            return res
        finally:
            self._acks.pop(command, None)

    def command(self, command: int, params=(0, 0, 0, 0, 0, 0, 0), **kw) -> CommandResult:
        """Blocking :meth:`command_job`."""
        return self.run(self.command_job(command, params, **kw), mav_cmd_name(command))

    # -- parameters -----------------------------------------------------------------------------
    def _param_reply_after(self, name: str, seq: int):
        v = self._param_values.get(name)
        return v if v is not None and v[0] > seq else None

    def param_get_job(self, name: str, *, timeout_s: float | None = None, retries: int | None = None) -> Gen:
        """Job: PARAM_REQUEST_READ → PARAM_VALUE; returns a :class:`ParamResult`."""
        if len(name) > 16:
            raise ValueError(f"parameter id {name!r} is longer than 16 characters")
        not_ready = self._not_ready(f"PARAM_REQUEST_READ {name}")
        if not_ready:
            return ParamResult(name, False, message=not_ready.message)
        timeout_s = self.ack_timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        ap = self.autopilot
        for attempt in range(retries + 1):
            seq = self._param_seq
            if not self.send(self.mav.param_request_read_encode(ap.system_id, ap.component_id, name.encode(), -1)):
                return ParamResult(name, False, attempts=attempt, message=f"{name}: link lost")
            deadline = self.now() + timeout_s
            while self.now() < deadline:
                v = self._param_reply_after(name, seq)
                if v is not None:
                    value = ap.profile.decode_param(v[1], v[2])
                    return ParamResult(name, True, value, v[2], attempt + 1, f"{name} = {value:g}")
                if not self.link_ok:
                    return ParamResult(name, False, attempts=attempt + 1, message=f"{name}: link lost")
                yield deadline
        return ParamResult(name, False, attempts=retries + 1,
                           message=f"{name}: no PARAM_VALUE after {retries + 1} requests (no such parameter?)")

    def param_set_job(self, name: str, value: float, *, param_type: int | None = None,
                      timeout_s: float | None = None, retries: int | None = None) -> Gen:
        """Job: PARAM_SET and read back the PARAM_VALUE the autopilot answers with; ok only if it
        now holds ``value``. The type is learned with a read first if not given."""
        if not math.isfinite(value):
            raise ValueError(f"parameter {name}: value must be finite, got {value!r}")
        if param_type is None:
            got = yield from self.param_get_job(name, timeout_s=timeout_s, retries=retries)
            if not got.ok:
                return got
            param_type = got.param_type
        timeout_s = self.ack_timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        ap = self.autopilot
        raw = ap.profile.encode_param(value, param_type)
        for attempt in range(retries + 1):
            if not self.link_ok:
                return ParamResult(name, False, attempts=attempt, message=f"{name}: link lost")
            seq = self._param_seq
            self.send(self.mav.param_set_encode(ap.system_id, ap.component_id, name.encode(), raw, param_type))
            deadline = self.now() + timeout_s
            while self.now() < deadline:
                v = self._param_reply_after(name, seq)
                if v is not None:
                    got = ap.profile.decode_param(v[1], v[2])
                    if abs(got - value) <= 1e-6 * max(1.0, abs(value)):
                        return ParamResult(name, True, got, v[2], attempt + 1, f"{name} set to {got:g}")
                    return ParamResult(name, False, got, v[2], attempt + 1,
                                       f"{name}: asked for {value:g}, the autopilot holds {got:g}")
                yield deadline
        return ParamResult(name, False, attempts=retries + 1,
                           message=f"{name}: no PARAM_VALUE after {retries + 1} PARAM_SETs")

    def param_get(self, name: str, **kw) -> ParamResult:
        return self.run(self.param_get_job(name, **kw), f"get {name}")

    def param_set(self, name: str, value: float, **kw) -> ParamResult:
        return self.run(self.param_set_job(name, value, **kw), f"set {name}")

    # -- lifecycle ------------------------------------------------------------------------------
    def close(self) -> None:
        if not self._closed:
            self._closed = True
            for j in self._jobs:
                j.cancel()
            self._jobs.clear()
            self.transport.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
