"""The bridge's PX4 profile against a PX4-behaving MAVLink peer over a real UDP socket.

PX4 SITL cannot run here; ``--firmware px4`` of the simulator is a test double speaking PX4's
relevant behaviour on the wire (heartbeat and custom_mode encoding, byte-wise parameters,
DO_REPOSITION, the Precision Land mode, LANDING_TARGET in MAV_FRAME_LOCAL_NED).
"""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from firmware_bridge import Bridge, CommandStatus, PX4Profile
from mav_ssl.sim.vehicle_process import SimProcess


@pytest.fixture
def px4(tmp_path):
    sim = SimProcess(firmware="px4", transport="udp", speedup=8.0, ekf_delay_s=1.0,
                     truth_file=tmp_path / "truth.jsonl").start()
    yield sim
    sim.close()


def _fly(b, alt=8.0):
    assert b.connect(timeout_s=10).ok
    assert b.wait_until(lambda: b.state.p_ned_m is not None and b.state.lat_deg is not None, 10)
    r = b.arm_and_takeoff(alt)
    assert r.accepted, r.message
    assert [s.name for s in r.steps] == ["MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_NAV_TAKEOFF"]  # no GUIDED on PX4
    assert b.wait_until(lambda: b.state.mode == "AUTO.LOITER" and abs(b.state.p_ned_m[2] + alt) < 0.3, 15)


def test_px4_profile_mission_with_bytewise_params_reposition_and_precision_land(px4):
    with Bridge(px4.conn) as b:
        _fly(b)
        assert isinstance(b.profile, PX4Profile) and b.link.autopilot.autopilot == M.MAV_AUTOPILOT_PX4
        # An INT32 parameter travels as its bytes in the float: a C cast would be read as garbage.
        assert b.link.param_get("PLD_MAX_SRCH").value == 3
        r = b.link.param_set("PLD_MAX_SRCH", 5)
        assert r.ok and r.value == 5, r.message
        assert b.link.param_get("PLD_HACC_RAD").value == pytest.approx(0.2)

        r = b.relocate(5.0, 0.0, -8.0)
        assert r.accepted and b.link.sent_commands["MAV_CMD_DO_REPOSITION"] == 1, r.message
        assert b.wait_until(lambda: math.hypot(b.state.p_ned_m[0] - 5, b.state.p_ned_m[1]) < 0.2
                            and abs(b.state.p_ned_m[2] + 8) < 0.2, 15)

        target = np.array([5.0, 1.5])
        r = b.land_at(*target, reposition="never")
        assert r.accepted and r.name == "set mode AUTO.PRECLAND", r.message
        assert b.wait_until(lambda: b.landing.phase == "landed", 60), b.landing
        assert b.landing.precision is True
        assert not any("unsupported" in s.text for s in b.link.statustexts)  # LOCAL_NED was the frame
    td = [e for e in px4.truth_events() if e["event"] == "touchdown"]
    assert len(td) == 1 and np.hypot(*(np.array(td[0]["p_ned"][:2]) - target)) < 0.3


def test_px4_abort_stops_the_target_stream_and_holds(px4):
    with Bridge(px4.conn) as b:
        _fly(b)
        assert b.land_at(3.0, 0.0, reposition="never").accepted
        b.wait_until(lambda: False, 0.4)
        r = b.abort("obstacle seen")
        assert r.accepted and r.name == "abort", r.message
        n = b.landing.n_targets_sent
        assert n > 0 and b.landing.phase == "aborted"
        assert b.wait_until(lambda: b.state.mode == "AUTO.LOITER", 3)
        b.wait_until(lambda: False, 0.5)
        assert b.landing.n_targets_sent == n and b.link.sent["LANDING_TARGET"] == n
        assert b.state.in_air and b.state.armed
        r = b.link.command(M.MAV_CMD_DO_REPOSITION, (-1, 0, 0, math.nan, 0, 0, 0))  # without CHANGE_MODE
        assert r.status is CommandStatus.REJECTED and r.result_name == "MAV_RESULT_UNSUPPORTED"
