"""The built-in simulator behaves as ArduPilot Copter on the wire.

Driven by a bare MAVLink 2 client written here on pymavlink's codec and a socket (not the bridge:
the simulator is the bridge's test partner, so it is checked on its own).
"""
import math
import select
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mav_ssl.sim.vehicle_process import SimProcess

GUIDED, LOITER, LAND = 4, 5, 9


class Gcs:
    """Minimal MAVLink 2 ground station over TCP (system 255, component 190)."""

    def __init__(self, port: int, timeout_s: float = 5.0):
        end = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self.texts: list[str] = []
        self.last: dict[str, object] = {}
        self.log: list[tuple[float, object]] = []
        self.closed = False

    def close(self):
        self.sock.close()

    def send(self, msg):
        self.sock.sendall(msg.pack(self.mav))

    def pump(self, timeout_s: float = 0.0) -> list:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        out = []
        if r:
            try:
                data = self.sock.recv(65536)
            except (ConnectionResetError, BlockingIOError):
                data = b""
            if not data:
                self.closed = True
                return out
            for m in self.mav.parse_buffer(data) or []:
                t = m.get_type()
                if t == "BAD_DATA":
                    continue
                self.last[t] = m
                self.log.append((time.monotonic(), m))
                if t == "STATUSTEXT":
                    self.texts.append(m.text)
                out.append(m)
        return out

    def wait(self, pred, timeout_s: float):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self.pump(0.02):
                if pred(m):
                    return m
            if self.closed:
                return None
        return None

    def wait_type(self, t, timeout_s=3.0, cond=lambda m: True):
        return self.wait(lambda m: m.get_type() == t and cond(m), timeout_s)

    def cmd(self, command, *params, target=(1, 1), timeout_s=2.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(target[0], target[1], command, 0, *p))
        ack = self.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command)
        return None if ack is None else ack.result

    def interval(self, msg_id, hz):
        return self.cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0 else -1)

    def mode(self, n):
        return self.cmd(M.MAV_CMD_DO_SET_MODE, 1, n)

    def hb(self):
        return self.wait_type("HEARTBEAT", 3.0)

    def pos(self):
        m = self.last["LOCAL_POSITION_NED"]
        return np.array([m.x, m.y, m.z])

    def goto(self, n, e, d, frame=M.MAV_FRAME_LOCAL_NED):
        mask = 0b110111111000  # position only
        self.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, n, e, d, *[0.0] * 8))

    def run(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump(0.02)

    def sim_time(self) -> float:
        """Autopilot time (s) of the newest SYSTEM_TIME (streamed at 20 Hz once asked)."""
        if "SYSTEM_TIME" not in self.last:
            assert self.interval(M.MAVLINK_MSG_ID_SYSTEM_TIME, 20) == M.MAV_RESULT_ACCEPTED
            assert self.wait_type("SYSTEM_TIME", 3)
        return self.last["SYSTEM_TIME"].time_boot_ms / 1000

    def run_sim(self, seconds, every=None):
        """Let ``seconds`` of *autopilot* time pass (robust to a simulator slower than asked);
        ``every()`` is called between receives (e.g. to keep sending something)."""
        end = self.sim_time() + seconds
        deadline = time.monotonic() + 30
        while self.sim_time() < end and time.monotonic() < deadline:
            if every is not None:
                every()
            self.pump(0.02)


def _fly_to(g, d, timeout_s=10.0):
    return g.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z - d) < 0.15 and abs(m.vz) < 0.1, timeout_s)


def _take_off(g, alt):
    assert g.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == M.MAV_RESULT_ACCEPTED
    assert g.wait_type("LOCAL_POSITION_NED", 5.0) is not None  # EKF origin set
    assert g.mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert g.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert g.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == M.MAV_RESULT_ACCEPTED
    assert _fly_to(g, -0.12 - alt) is not None


def test_before_the_ekf_has_an_origin_copter_refuses_and_says_why():
    with SimProcess(speedup=4, ekf_delay_s=1e6) as sim:
        g = Gcs(sim.port)
        hb = g.hb()
        assert (hb.type, hb.autopilot, hb.custom_mode) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
        assert hb.get_srcComponent() == 1 and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert g.mode(GUIDED) == M.MAV_RESULT_FAILED
        assert "Mode change to GUIDED failed: requires position" in g.texts
        assert g.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
        assert "PreArm: Need Position Estimate" in g.texts
        assert g.mode(99) == M.MAV_RESULT_FAILED and "No such mode 99" in g.texts
        assert g.cmd(M.MAV_CMD_NAV_LOITER_TURNS) == M.MAV_RESULT_UNSUPPORTED
        assert g.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1), timeout_s=0.5) is None  # not for it
        assert g.interval(9999, 10) == M.MAV_RESULT_FAILED
        g.send(M.MAVLink_set_mode_message(1, 1, GUIDED))  # the old SET_MODE message
        ack = g.wait_type("COMMAND_ACK", 2, lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
        assert ack.result == M.MAV_RESULT_FAILED
        assert g.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == M.MAV_RESULT_ACCEPTED
        g.run(0.5)
        assert "LOCAL_POSITION_NED" not in g.last  # no position before the EKF origin
        # PLND_ group hidden while PLND_ENABLED is 0 (AP_PARAM_FLAG_ENABLE).
        g.send(M.MAVLink_param_request_read_message(1, 1, b"PLND_TYPE", -1))
        assert g.wait_type("PARAM_VALUE", 0.5) is None
        g.send(M.MAVLink_param_set_message(1, 1, b"PLND_ENABLED", 1.0, M.MAV_PARAM_TYPE_INT8))
        assert g.wait_type("PARAM_VALUE", 2, lambda m: m.param_id == "PLND_ENABLED").param_value == 1.0
        g.send(M.MAVLink_param_request_read_message(1, 1, b"PLND_TYPE", -1))
        assert g.wait_type("PARAM_VALUE", 2, lambda m: m.param_id == "PLND_TYPE").param_value == 0.0
        g.close()


def test_message_intervals_are_honoured_in_simulated_time():
    speed = 4.0
    with SimProcess(speedup=speed, ekf_delay_s=1e6) as sim:
        g = Gcs(sim.port)
        assert g.interval(M.MAVLINK_MSG_ID_ATTITUDE, 25) == M.MAV_RESULT_ACCEPTED
        t0 = time.monotonic()
        g.run(1.5)
        att = [(t, m) for t, m in g.log if m.get_type() == "ATTITUDE" and t > t0 + 0.25]
        stamps = np.array([m.time_boot_ms for _, m in att])
        assert np.median(np.diff(stamps)) == pytest.approx(40, abs=1)  # 25 Hz of autopilot time
        wall = (len(att) - 1) / (att[-1][0] - att[0][0])
        assert wall == pytest.approx(25 * speed, rel=0.15)  # the speed-up runs its clock 4x
        assert g.interval(M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
        g.run(0.2)
        n = sum(1 for _, m in g.log if m.get_type() == "ATTITUDE")
        g.run(0.5)
        assert sum(1 for _, m in g.log if m.get_type() == "ATTITUDE") == n
        g.close()


def test_guided_only_accepts_copters_frames_and_nav_land_lands_where_it_is(tmp_path):
    with SimProcess(speedup=8, ekf_delay_s=1, truth_file=tmp_path / "t.jsonl") as sim:
        g = Gcs(sim.port)
        _take_off(g, 5.0)
        assert "Arming motors" in g.texts
        d = -5.12
        here = g.pos()
        g.goto(0.0, 10.0, d, frame=M.MAV_FRAME_BODY_FRD)  # not one of Copter's frames: it stops
        g.run(0.4)
        assert np.linalg.norm(g.pos() - here) < 0.3
        assert g.interval(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10) == M.MAV_RESULT_ACCEPTED
        g.goto(3.0, 0.0, d)
        pt = g.wait_type("POSITION_TARGET_LOCAL_NED", 2, lambda m: abs(m.x - 3) < 1e-3)
        assert pt is not None and pt.coordinate_frame == M.MAV_FRAME_LOCAL_NED
        assert g.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.x - 3) < 0.1 and abs(m.vx) < 0.1, 10)
        assert g.mode(LOITER) == M.MAV_RESULT_ACCEPTED
        g.goto(0.0, 0.0, d)  # outside GUIDED: ignored
        g.run(0.5)
        assert abs(g.pos()[0] - 3.0) < 0.2
        # NAV_LAND with the coordinates of somewhere 1 km away: Copter lands where it is.
        assert g.cmd(M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, -35.36, 149.18, 0) == M.MAV_RESULT_ACCEPTED
        assert g.wait_type("HEARTBEAT", 3, lambda m: m.custom_mode == LAND)
        assert g.interval(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5) == M.MAV_RESULT_ACCEPTED
        assert g.wait_type("EXTENDED_SYS_STATE", 3, lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING)
        assert g.wait_type("EXTENDED_SYS_STATE", 20, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        assert "Disarming motors" in g.texts or g.wait_type("STATUSTEXT", 3, lambda m: m.text == "Disarming motors")
        g.close()
    td = [e for e in sim.truth_events() if e["event"] == "touchdown"]
    assert len(td) == 1 and abs(td[0]["p_ned"][0] - 3.0) < 0.2 and abs(td[0]["p_ned"][1]) < 0.2


def test_disarms_by_itself_ten_seconds_after_arming_without_takeoff():
    with SimProcess(speedup=8, ekf_delay_s=1) as sim:
        g = Gcs(sim.port)
        assert g.interval(M.MAVLINK_MSG_ID_SYSTEM_TIME, 20) == M.MAV_RESULT_ACCEPTED
        assert g.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 5) == M.MAV_RESULT_ACCEPTED
        assert g.wait_type("LOCAL_POSITION_NED", 5)
        assert g.mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        assert g.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        t_arm = g.last["SYSTEM_TIME"].time_boot_ms
        assert g.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Disarming motors", 5)
        t_disarm = g.last["SYSTEM_TIME"].time_boot_ms
        assert (t_disarm - t_arm) / 1000 == pytest.approx(10.0, abs=0.3)  # DISARM_DELAY
        assert not g.hb().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        g.close()


def _target_body(g, sim_s):
    """Send a BODY_FRD target every receive for ``sim_s`` seconds of autopilot time (> 10 Hz)."""
    msg = M.MAVLink_landing_target_message(0, 0, M.MAV_FRAME_BODY_FRD, 0.1, 0.0, 5.0, 0, 0, 0.5, 0.0, 4.97,
                                           (1, 0, 0, 0), 3, 1)
    g.run_sim(sim_s, every=lambda: g.send(msg))


def test_plnd_type_is_read_at_boot_and_only_body_frd_targets_are_used():
    with SimProcess(speedup=4, ekf_delay_s=0.5, reboot_s=0.3, params={"PLND_ENABLED": 1, "PLND_TYPE": 0}) as sim:
        g = Gcs(sim.port)
        _target_body(g, 3.0)
        assert not any(t.startswith("PrecLand") for t in g.texts)  # no backend: PLND_TYPE was 0 at boot
        g.send(M.MAVLink_param_set_message(1, 1, b"PLND_TYPE", 1.0, M.MAV_PARAM_TYPE_INT8))
        assert g.wait_type("PARAM_VALUE", 2, lambda m: m.param_id == "PLND_TYPE").param_value == 1.0
        _target_body(g, 3.0)
        assert not any(t.startswith("PrecLand") for t in g.texts)  # still not: it is read at boot
        assert g.cmd(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_ACCEPTED
        assert g.wait(lambda m: False, 2.0) is None and g.closed  # the TCP link drops
        g.close()
        g = Gcs(sim.port, timeout_s=5)  # and comes back
        assert g.hb() is not None
        _target_body(g, 2.5)  # "Init Complete" after 2 s of targets
        assert "PrecLand: Target Found" in g.texts and "PrecLand: Init Complete" in g.texts
        g.send(M.MAVLink_landing_target_message(0, 0, M.MAV_FRAME_LOCAL_NED, 0, 0, 5.0, 0, 0, 1.0, 2.0, 0.0,
                                                (1, 0, 0, 0), 3, 1))
        g.send(M.MAVLink_landing_target_message(0, 0, M.MAV_FRAME_LOCAL_NED, 0, 0, 5.0, 0, 0, 1.0, 2.0, 0.0,
                                                (1, 0, 0, 0), 3, 1))
        g.run_sim(1.0)
        assert g.texts.count("Plnd: Frame not supported ") == 1
        g.run_sim(1.5)  # 2.5 s of autopilot time without a usable target
        assert "PrecLand: Target Lost" in g.texts
        # A flying (armed) Copter refuses to reboot.
        assert g.mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        assert g.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert g.cmd(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_FAILED
        g.close()


def test_accelerating_tilts_the_vehicle_and_the_gyros_see_it():
    with SimProcess(speedup=8, ekf_delay_s=1) as sim:
        g = Gcs(sim.port)
        _take_off(g, 5.0)
        assert g.interval(M.MAVLINK_MSG_ID_ATTITUDE, 50) == M.MAV_RESULT_ACCEPTED
        assert g.interval(M.MAVLINK_MSG_ID_HIGHRES_IMU, 50) == M.MAV_RESULT_ACCEPTED
        g.run_sim(1.0)
        t0 = time.monotonic()
        g.goto(10.0, 0.0, -5.12)
        g.run_sim(5.5)  # accelerate, cruise, brake
        att = [m for t, m in g.log if t > t0 and m.get_type() == "ATTITUDE"]
        imu = [m for t, m in g.log if t > t0 and m.get_type() == "HIGHRES_IMU"]
        pitch = np.array([m.pitch for m in att])
        assert pitch.min() < -math.radians(8) and pitch.max() > math.radians(8)  # nose down, then up
        # Body pitch rate q integrates to the pitch change (roll ~ 0, heading held).
        ta = np.array([m.time_boot_ms for m in att]) / 1e3
        i = int(np.argmin(pitch))
        ti = np.array([m.time_usec for m in imu]) / 1e6
        q = np.array([m.ygyro for m in imu])
        sel = (ti > ta[0]) & (ti <= ta[i])
        integral = np.trapezoid(np.r_[q[sel]], ti[sel])
        assert integral == pytest.approx(pitch[i] - pitch[0], abs=0.01)
        g.close()


def test_steady_wind_makes_the_hover_lean_into_it():
    from mav_ssl.sim.vehicle_model import GRAVITY_M_S2, VehicleConfig

    with SimProcess(speedup=8, ekf_delay_s=1, extra_args=["--wind", "4,0"]) as sim:  # 4 m/s from the north
        g = Gcs(sim.port)
        _take_off(g, 5.0)
        assert g.interval(M.MAVLINK_MSG_ID_ATTITUDE, 20) == M.MAV_RESULT_ACCEPTED
        g.run_sim(8.0)  # settle
        t0 = time.monotonic()
        g.run_sim(4.0)
        pitch = np.mean([m.pitch for t, m in g.log if t > t0 and m.get_type() == "ATTITUDE"])
        # The wind pushes south: thrust tilts north, nose down by atan(drag * wind / g).
        want = -math.atan(VehicleConfig().drag_1_s * 4.0 / GRAVITY_M_S2)
        assert pitch == pytest.approx(want, abs=0.01)
        assert np.linalg.norm(g.pos()[:2]) < 0.3
        g.close()


def _box_scenario(tmp_path):
    from importlib import resources

    tex = resources.files("mav_ssl.sim") / "data" / "textures"
    p = tmp_path / "box.toml"
    p.write_text(f"""
name = "one_box"
description = "a 2 x 2 x 3 m box 10 m north"
[ground]
texture = "{tex / 'grass.png'}"
scale_m_px = 0.01
[[obstacles]]
type = "box"
north_m = 10.0
east_m = 0.0
size_m = [2.0, 2.0]
height_m = 3.0
texture = "{tex / 'brick.png'}"
scale_m_px = 0.005
""")
    return p


def test_rangefinder_sees_obstacles_and_truth_records_contact_and_touchdown(tmp_path):
    scen = _box_scenario(tmp_path)
    truth = tmp_path / "truth.jsonl"
    with SimProcess(speedup=8, ekf_delay_s=1, scenario=str(scen), truth_file=truth) as sim:
        g = Gcs(sim.port)
        _take_off(g, 1.5)
        assert g.interval(M.MAVLINK_MSG_ID_DISTANCE_SENSOR, 10) == M.MAV_RESULT_ACCEPTED
        g.run(0.5)  # settle at the takeoff altitude
        ds = g.last["DISTANCE_SENSOR"]
        assert ds.orientation == M.MAV_SENSOR_ROTATION_PITCH_270
        assert ds.current_distance / 100 == pytest.approx(1.62, abs=0.05)  # ground 1.62 m below the body
        g.goto(10.0, 0.0, -1.62)  # straight into the box side
        g.run(1.2)
        g.goto(10.0, 0.0, -6.12)  # up out of it, over its top
        assert _fly_to(g, -6.12) is not None
        g.run(0.3)
        ds = g.last["DISTANCE_SENSOR"]
        assert ds.current_distance / 100 == pytest.approx(6.12 - 3.0, abs=0.05)
        assert g.cmd(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        assert g.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Disarming motors", 15)
        g.close()
    ev = sim.truth_events()
    contacts = [e for e in ev if e["event"] == "contact"]
    assert len(contacts) == 1 and contacts[0]["obstacle"] == 0
    assert contacts[0]["p_ned"][0] == pytest.approx(9.0 - 0.3, abs=0.1)  # disc radius 0.3 m meets the face
    assert any(e["event"] == "contact_end" for e in ev)
    td = [e for e in ev if e["event"] == "touchdown"]
    assert len(td) == 1 and td[0]["surface"] == 0 and td[0]["p_ned"][2] == pytest.approx(-3.12, abs=0.01)
