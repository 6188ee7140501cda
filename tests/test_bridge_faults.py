"""Link faults between real processes: a killed and restarted autopilot, a silent link, garbage.

A man-in-the-middle TCP proxy (a thread of the test) sits between the bridge and the simulator:
it logs every message the module sends, can black-hole the autopilot's side, drop the module's
commands, answer them itself, and inject bytes into what the module receives.
"""
import math
import select
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from firmware_bridge import Bridge, CommandStatus
from mav_ssl.sim.vehicle_process import SimProcess, free_port


class Mitm:
    """TCP proxy module <-> simulator, message by message (so injections never split a packet)."""

    def __init__(self, upstream_port: int):
        self.upstream = upstream_port
        self.port = free_port()
        self.lsock = socket.socket()
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind(("127.0.0.1", self.port))
        self.lsock.listen(1)
        self.blackhole = False  # drop everything the autopilot sends
        self.drop_up: set[str] = set()  # message types from the module not passed on
        self.answer = None  # answer(msg) -> bytes | None, for dropped module messages
        self.up_log: list[tuple[float, object]] = []
        self._inject: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def inject(self, data: bytes) -> None:
        with self._lock:
            self._inject.append(data)

    def sent_since(self, t0: float) -> list[str]:
        with self._lock:
            return [m.get_type() for t, m in self.up_log if t >= t0]

    def close(self):
        self._stop = True
        self.thread.join(timeout=2)
        self.lsock.close()

    def _run(self):
        self.lsock.settimeout(0.2)
        while not self._stop:
            try:
                client, _ = self.lsock.accept()
            except socket.timeout:
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.upstream))
            except OSError:
                client.close()
                continue
            self._pump(client, up)

    def _pump(self, client, up):
        p_up = M.MAVLink(None)
        p_up.robust_parsing = True
        p_down = M.MAVLink(None)
        p_down.robust_parsing = True
        client.setblocking(False)
        up.setblocking(False)
        try:
            while not self._stop:
                r, _, _ = select.select([client, up], [], [], 0.02)
                if client in r:
                    data = client.recv(65536)
                    if not data:
                        return
                    for m in p_up.parse_buffer(data) or []:
                        if m.get_type() == "BAD_DATA":
                            continue
                        with self._lock:
                            self.up_log.append((time.monotonic(), m))
                        if m.get_type() in self.drop_up:
                            reply = self.answer(m) if self.answer else None
                            if reply:
                                client.sendall(reply)
                            continue
                        up.sendall(m.get_msgbuf())
                if up in r:
                    data = up.recv(65536)
                    if not data:
                        return
                    out = bytearray()
                    for m in p_down.parse_buffer(data) or []:
                        if m.get_type() != "BAD_DATA":
                            out += m.get_msgbuf()
                    if not self.blackhole:
                        client.sendall(bytes(out))
                with self._lock:
                    inj, self._inject = self._inject, []
                for chunk in inj:
                    client.sendall(chunk)
        except OSError:
            return
        finally:
            client.close()
            up.close()


@pytest.fixture
def sim_and_proxy():
    sim = SimProcess(speedup=4.0, ekf_delay_s=1.0, reboot_s=0.5).start()
    proxy = Mitm(sim.port)
    yield sim, proxy
    proxy.close()
    sim.close()


COMMANDS = {"COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "LANDING_TARGET", "PARAM_SET",
            "PARAM_REQUEST_READ", "SET_MODE", "NAMED_VALUE_FLOAT", "STATUSTEXT"}


def test_autopilot_killed_mid_flight_then_restarted(tmp_path):
    with SimProcess(speedup=4.0, ekf_delay_s=1.0) as sim, Bridge(sim.conn, silent_timeout_s=1.0) as b:
        assert b.connect(timeout_s=10).ok
        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)
        assert b.arm_and_takeoff(5.0).accepted
        assert b.wait_until(lambda: b.state.p_ned_m[2] < -2.0, 10)

        t_kill = time.monotonic()
        sim.kill()
        assert b.wait_until(lambda: not b.link.link_ok, 1.5)
        assert time.monotonic() - t_kill <= 1.0 + 0.5  # reported within its timeout
        assert b.link.events[-1].kind == "lost" and "link lost" in b.link.events[-1].text
        sent_before = dict(b.link.sent)
        results = [b.arm(), b.set_mode("LOITER"), b.relocate(1, 1, -5), b.land_at(1, 1), b.abort("test")]
        assert all(r.status is CommandStatus.LINK_LOST and r.attempts == 0 for r in results), results
        assert b.send_status(flow_roughness=0.5) == 0 and not b.announce("anyone?")
        b.wait_until(lambda: False, 1.0)
        assert dict(b.link.sent) == sent_before  # nothing went out, not even to a reconnecting socket
        assert b.link.suppressed["STATUSTEXT"] >= 1

        sim.start()  # a new autopilot process on the same port (boots disarmed on the ground)
        assert b.wait_until(lambda: b.link.link_ok, 5.0)
        # The new process's clock started again: a reboot, seen from the first stamped message.
        assert b.wait_until(lambda: b.state.boot_count == 1, 2.0)
        assert [e.kind for e in b.link.events][-3:] == ["lost", "recovered", "reboot"]
        # Streams were requested again (a rebooted ArduPilot forgets them) and arrive.
        n = b.link.received["ATTITUDE"]
        assert b.wait_until(lambda: b.link.received["ATTITUDE"] > n + 20, 3.0)
        assert b.set_mode("STABILIZE").accepted


def test_silent_link_is_lost_within_timeout_sends_only_heartbeat_and_recovers(sim_and_proxy):
    sim, proxy = sim_and_proxy
    with Bridge(f"tcp:127.0.0.1:{proxy.port}", silent_timeout_s=1.0) as b:
        assert b.connect(timeout_s=10).ok
        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)
        t0 = time.monotonic()
        proxy.blackhole = True
        assert b.wait_until(lambda: not b.link.link_ok, 2.0)
        assert time.monotonic() - t0 < 1.0 + 0.3
        t_lost = time.monotonic()
        assert b.arm().status is CommandStatus.LINK_LOST
        b.announce("are you there")
        b.send_status(flow_roughness=1.0, entropy=0.2)
        b.wait_until(lambda: False, 2.5)
        sent = proxy.sent_since(t_lost)
        assert sent and set(sent) == {"HEARTBEAT"}  # presence only: the autopilot must still see us
        hb = [m for t, m in proxy.up_log if t >= t_lost]
        assert all(m.get_srcComponent() == 191 and m.get_srcSystem() == 1 and m.type == M.MAV_TYPE_ONBOARD_CONTROLLER
                   and m.autopilot == M.MAV_AUTOPILOT_INVALID for m in hb)
        assert 2 <= len(hb) <= 4  # 1 Hz
        proxy.blackhole = False
        assert b.wait_until(lambda: b.link.link_ok, 3.0)
        assert b.link.events[-1].kind == "recovered" and b.state.boot_count == 0
        assert b.link.param_get("DISARM_DELAY").value == 10


def _pack(msg, sysid=1, compid=1, seq=[0]):
    mav = M.MAVLink(None, sysid, compid)
    seq[0] = (seq[0] + 1) % 256
    mav.seq = seq[0]
    return msg.pack(mav)


def test_garbage_and_nonsense_on_the_link_cause_no_crash_and_no_command(sim_and_proxy):
    sim, proxy = sim_and_proxy
    rng = np.random.default_rng(7)
    with Bridge(f"tcp:127.0.0.1:{proxy.port}", silent_timeout_s=2.0) as b:
        assert b.connect(timeout_s=10).ok
        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)
        b.wait_until(lambda: False, 0.5)
        mode, t_map = b.state.mode, b.link.clock.to_local(100.0)
        nan = math.nan
        junk = [
            _pack(M.MAVLink_attitude_message(10, nan, nan, nan, nan, 0, 0)),
            _pack(M.MAVLink_attitude_message(0xFFFFFFF0, 0.1, 0.1, 0.1, 0, 0, 0)),  # absurd time
            _pack(M.MAVLink_local_position_ned_message(1000, 1e9, -1e9, nan, 0, 0, 0)),
            _pack(M.MAVLink_global_position_int_message(1000, 2**31 - 1, 2**31 - 1, 0, 0, 0, 0, 0, 0)),
            _pack(M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)),  # same ids, other autopilot
            _pack(M.MAVLink_heartbeat_message(2, 3, 128, 9, 4, 3), sysid=42),  # another vehicle, "LAND armed"
            _pack(M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 99, 99)),
            _pack(M.MAVLink_command_ack_message(M.MAV_CMD_NAV_LAND, 0, 0, 0, 1, 191)),  # for nothing pending
            _pack(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)),
            _pack(M.MAVLink_param_value_message(b"PLND_TYPE", nan, 9, 10, 1)),
            _pack(M.MAVLink_statustext_message(6, bytes(rng.integers(0, 256, 50, dtype=np.uint8)), 7, 0)),
            _pack(M.MAVLink_distance_sensor_message(1000, 20, 10, 5, 0, 0, 25, 0, 0, 0, (0, 0, 0, 0), 0)),
            _pack(M.MAVLink_extended_sys_state_message(0, 200)),
        ]
        # A MAVLink 2 frame with a message id no dialect knows, and frames with broken checksums.
        unknown = bytes([0xFD, 9, 0, 0, 5, 1, 1]) + (60123).to_bytes(3, "little") + bytes(9) + b"\x12\x34"
        broken = bytearray(junk[0])
        broken[-1] ^= 0xFF
        t0 = time.monotonic()
        for _ in range(20):
            proxy.inject(bytes(rng.integers(0, 256, 2000, dtype=np.uint8)))
            proxy.inject(b"".join(junk) + unknown + bytes(broken))
            b.wait_until(lambda: False, 0.1)
        b.wait_until(lambda: False, 1.0)
        sent = proxy.sent_since(t0)
        assert not (set(sent) & COMMANDS), sent  # nothing but heartbeats in response
        assert b.link.link_ok and b.state.mode == mode and b.state.armed is False
        assert b.state.autopilot == "ArduPilot" and b.link.autopilot.system_id == 1
        assert np.all(np.isfinite(b.state.R_ned_body)) and np.all(np.isfinite(b.state.p_ned_m))
        assert abs(b.state.p_ned_m[0]) < 1.0
        assert abs(b.link.clock.to_local(100.0) - t_map) < 0.05  # the time mapping was not dragged
        # Each kind was seen and set aside (random bytes before a frame can swallow some of it,
        # so not all 20 copies of each arrive whole).
        ig = b.link.ignored
        assert ig["bad data"] > 0 and ig["from another system/component"] >= 5
        assert ig["COMMAND_ACK for someone else"] >= 5 and ig["heartbeat with another autopilot type"] >= 5
        assert ig["COMMAND_ACK for no pending command"] >= 5 and ig["unknown message id"] >= 1
        assert b.link.telemetry.rejected["ATTITUDE"] >= 5
        assert b.set_mode("LOITER").accepted  # and the link still works


def test_acks_must_match_and_missing_acks_time_out_after_bounded_retries(sim_and_proxy):
    sim, proxy = sim_and_proxy
    with Bridge(f"tcp:127.0.0.1:{proxy.port}", ack_timeout_s=0.3, retries=2) as b:
        assert b.connect(timeout_s=10).ok
        proxy.drop_up = {"COMMAND_LONG"}
        # The autopilot never sees the command; someone answers for another component.
        proxy.answer = lambda m: _pack(M.MAVLink_command_ack_message(m.command, 0, 0, 0, 1, 55))
        t0 = time.monotonic()
        r = b.set_mode("LOITER")
        assert r.status is CommandStatus.TIMEOUT and r.attempts == 3
        tries = [m for t, m in proxy.up_log if t >= t0 and m.get_type() == "COMMAND_LONG"]
        assert [m.confirmation for m in tries] == [0, 1, 2]  # resent with the confirmation counting up
        assert 0.9 - 0.05 <= time.monotonic() - t0 < 1.5
        # A correctly addressed refusal is a refusal, reported as such.
        proxy.answer = lambda m: _pack(M.MAVLink_command_ack_message(m.command, M.MAV_RESULT_DENIED, 0, 0, 1, 191))
        r = b.set_mode("LOITER")
        assert r.status is CommandStatus.REJECTED and r.result_name == "MAV_RESULT_DENIED" and r.attempts == 1
        proxy.drop_up = set()
        assert b.set_mode("STABILIZE").accepted


def test_status_values_decision_texts_and_the_tlog_reach_the_autopilot(sim_and_proxy, tmp_path):
    from pymavlink import mavutil

    from firmware_bridge.tlog import TlogWriter

    sim, proxy = sim_and_proxy
    tlog = TlogWriter(tmp_path / "telemetry.tlog")
    with Bridge(f"tcp:127.0.0.1:{proxy.port}", packet_hook=tlog, status_hz=5.0) as b:
        assert b.connect(timeout_s=10).ok
        t0 = time.monotonic()
        assert b.send_status(flow_roughness=0.42, appearance_roughness=0.31, entropy=0.9, n_corners=57.0) == 4
        assert b.send_status(flow_roughness=0.5) == 0  # capped at status_hz per name
        assert b.send_status(entropy=math.nan) == 0  # not a value: not sent
        b.announce("relocating: rough surface below (flow 0.42 px, appearance 0.31 px)")
        b.wait_until(lambda: False, 0.3)
        with pytest.raises(ValueError):
            b.send_status(much_too_long_name=1.0)
    tlog.close()
    got = [m for t, m in proxy.up_log if t >= t0]
    nvf = {m.name: m.value for m in got if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert nvf == pytest.approx({"flow_rough": 0.42, "app_rough": 0.31, "entropy": 0.9, "n_corners": 57.0})
    chunks = [m for m in got if m.get_type() == "STATUSTEXT"]
    assert len(chunks) == 2 and chunks[0].id == chunks[1].id != 0 and [c.chunk_seq for c in chunks] == [0, 1]
    assert "".join(c.text for c in chunks).startswith("SSL: relocating: rough surface")
    # The log holds both directions, readable by pymavlink's own tlog reader.
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    types, comps = set(), set()
    while (m := log.recv_match()) is not None:
        types.add(m.get_type())
        comps.add(m.get_srcComponent())
    assert {"ATTITUDE", "NAMED_VALUE_FLOAT", "COMMAND_LONG", "COMMAND_ACK"} <= types and {1, 191} <= comps
