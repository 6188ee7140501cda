"""The bridge against the built-in Copter simulator: real processes, real TCP sockets.

Ground truth comes from the simulator's truth file (where it really touched down), never from
the bridge's own telemetry.
"""
import math

import numpy as np
import pytest

from firmware_bridge import Bridge, CommandRejected, CommandStatus
from mav_ssl.sim.vehicle_process import SimProcess

SPEEDUP = 8.0


def _touchdowns(sim):
    return [e for e in sim.truth_events() if e["event"] == "touchdown"]


def _wait_alt(b, down_m, tol=0.3, timeout_s=15):
    return b.wait_until(lambda: b.state.p_ned_m is not None and abs(b.state.p_ned_m[2] - down_m) < tol, timeout_s)


def _wait_at(b, n, e, tol=0.2, timeout_s=15):
    def there():
        st = b.state
        return math.hypot(st.p_ned_m[0] - n, st.p_ned_m[1] - e) < tol and np.hypot(*st.v_ned_m_s[:2]) < 0.2
    return b.wait_until(there, timeout_s)


def test_mission_with_plnd_setup_reboot_relocation_and_precision_landing(tmp_path):
    truth = tmp_path / "truth.jsonl"
    with SimProcess(speedup=SPEEDUP, ekf_delay_s=2, reboot_s=0.5, truth_file=truth) as sim, Bridge(sim.conn) as b:
        c = b.connect(timeout_s=10)
        assert c.ok and c.autopilot == "ArduPilot", c.message
        assert b.link.autopilot.component_id == 1 and b.link.system_id == 1  # we joined the vehicle's system
        assert c.precland.usable is False  # Copter's defaults: PLND_ENABLED=0

        # PLND_TYPE is read at boot: the bridge sets both parameters, reads them back, reboots.
        pl = b.prepare_precision_landing()
        assert pl.usable, pl.message
        assert b.state.boot_count == 1
        boots = [e for e in sim.truth_events() if e["event"] == "boot"]
        assert len(boots) == 2 and boots[1]["params"]["PLND_TYPE"] == 1 and boots[0]["params"]["PLND_TYPE"] == 0

        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)  # EKF origin again after the reboot
        r = b.arm_and_takeoff(10.0)
        assert r.accepted, r.message
        assert [s.name for s in r.steps] == ["set mode GUIDED", "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_NAV_TAKEOFF"]
        assert _wait_alt(b, -10.0)
        assert b.link.clock.rate == pytest.approx(SPEEDUP, rel=0.05)
        rates = {s.name: s for s in b.stream_status(window_s=0.5)}  # 4 s of autopilot time
        assert rates["ATTITUDE"].rate_hz == pytest.approx(50.0, rel=0.2)
        assert rates["LOCAL_POSITION_NED"].rate_hz == pytest.approx(20.0, rel=0.2)

        r = b.relocate(5.0, 0.0, -10.0)
        assert r.accepted and "confirmed" in r.message, r.message
        assert _wait_at(b, 5.0, 0.0)

        target = np.array([5.0, 1.5])  # 1.5 m off the vehicle
        t0 = b.state.t_remote_s
        r = b.land_at(*target, reposition="never")
        assert r.accepted and r.name == "MAV_CMD_NAV_LAND", r.message
        assert b.wait_until(lambda: b.landing.phase == "landed", 60), b.landing
        t1 = b.state.t_remote_s
        texts = [s.text for s in b.link.statustexts]
        assert "PrecLand: Init Complete" in texts and not any("Frame not supported" in t for t in texts)
        assert b.landing.precision is True
        assert b.landing.n_targets_sent / (t1 - t0) >= 10.0  # LANDING_TARGET >= 10 Hz of autopilot time
        # Gaps over 100 ms of autopilot time (12.5 ms here) are rare even on a busy test machine.
        assert b.landing.n_targets_late < 0.1 * b.landing.n_targets_sent

    td = _touchdowns(sim)
    assert len(td) == 1 and td[0]["surface"] == "ground"
    assert np.hypot(*(np.array(td[0]["p_ned"][:2]) - target)) < 0.3


def test_plnd_disabled_lands_straight_down_and_no_reboot_in_flight(tmp_path):
    truth = tmp_path / "truth.jsonl"
    # PLND_TYPE=1 from an earlier boot, but precision landing switched off: Copter ignores the targets.
    params = {"PLND_ENABLED": 0, "PLND_TYPE": 1}
    with SimProcess(speedup=SPEEDUP, ekf_delay_s=2, params=params, truth_file=truth) as sim, Bridge(sim.conn) as b:
        assert b.connect(timeout_s=10).ok
        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)
        assert b.arm_and_takeoff(10.0).accepted
        assert _wait_alt(b, -10.0)
        start = b.state.p_ned_m[:2].copy()

        pl = b.prepare_precision_landing()  # flying: must not reboot, must say so
        assert pl.usable is False and "no reboot in flight" in pl.message
        assert b.link.sent_commands["MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN"] == 0
        assert b.link.sent_commands["MAV_CMD_DO_SET_MODE"] == 1  # only the GUIDED of the takeoff
        assert b.state.boot_count == 0 and b.link.link_ok and b.state.armed

        target = start + np.array([0.0, 1.5])
        r = b.land_at(*target, reposition="never")
        assert r.accepted, r.message
        assert b.wait_until(lambda: b.landing.phase == "landed", 60), b.landing
        assert b.landing.n_targets_sent > 100  # the targets were sent; the autopilot did not use them
        assert not any(s.text.startswith("PrecLand") for s in b.link.statustexts)
    td = _touchdowns(sim)
    assert len(td) == 1
    p = np.array(td[0]["p_ned"][:2])
    assert np.hypot(*(p - start)) < 0.3  # straight down, as Copter would
    assert np.hypot(*(p - target)) > 1.2


def test_refused_commands_surface_as_clear_errors():
    # An EKF that never gets an origin: Copter refuses arming and position modes.
    with SimProcess(speedup=4.0, ekf_delay_s=1e6) as sim, Bridge(sim.conn, ack_timeout_s=0.5, retries=1) as b:
        assert b.connect(timeout_s=10).ok
        r = b.arm()
        assert r.status is CommandStatus.REJECTED and r.result_name == "MAV_RESULT_FAILED"
        assert "PreArm: Need Position Estimate" in r.statustext and "PreArm: Need Position Estimate" in r.message
        with pytest.raises(CommandRejected) as e:
            r.raise_for_status()
        assert e.value.command == "MAV_CMD_COMPONENT_ARM_DISARM" and e.value.result_name == "MAV_RESULT_FAILED"

        r = b.set_mode("GUIDED")
        assert not r.accepted and any("requires position" in t for t in r.statustext)
        r = b.takeoff(5.0)
        assert r.status is CommandStatus.REJECTED
        r = b.link.command(18)  # MAV_CMD_NAV_LOITER_TURNS is a mission item: Copter does not take it
        assert r.status is CommandStatus.REJECTED and r.result_name == "MAV_RESULT_UNSUPPORTED"
        r = b.relocate(1.0, 0.0, -5.0)
        assert r.status is CommandStatus.NOT_SENT and "LOCAL_POSITION_NED" in r.message
        r = b.land_at(1.0, 0.0, -0.0)
        assert r.status is CommandStatus.NOT_SENT
        p = b.link.param_get("NO_SUCH_PARAM", timeout_s=0.3, retries=1)
        assert not p.ok and "no PARAM_VALUE" in p.message and p.attempts == 2
        p = b.link.param_set("PLND_TYPE", 1)  # hidden while PLND_ENABLED=0: no answer
        assert not p.ok
        assert b.link.param_get("PLND_ENABLED").value == 0
