"""Telemetry decoding and time look-ups against closed-form motion (synthetic MAVLink messages)."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from firmware_bridge.clock import ClockSync
from firmware_bridge.telemetry import Telemetry
from mav_ssl.geometry import euler_to_R, so3_log

OFFSET = 1000.0  # local = OFFSET + remote (rate 1, no delay: isolates interpolation from clock error)


def rates(t):
    return np.array([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.2 * np.cos(2 * np.pi * 0.3 * t), 0.1 + 0 * t])


def euler(t):
    return 0.2 * np.sin(t), 0.1 * np.cos(0.7 * t), -3.0 + 0.5 * t  # yaw wraps through -pi


def pos(t):
    return np.array([t, 2.0 * np.sin(t), -10.0 + 0 * t]), np.array([1.0, 2.0 * np.cos(t), 0.0])


def feed(tel, msg, t_remote):
    tel.clock.observe(t_remote, OFFSET + t_remote)
    return tel.handle(msg, t_remote)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture
def tel():
    t = Telemetry(ClockSync())
    for k in range(0, 501):  # 10 s of ATTITUDE + HIGHRES_IMU at 50 Hz, LOCAL_POSITION_NED at 10 Hz
        tr = k * 0.02
        r, p, y = euler(tr)
        w = rates(tr)
        feed(t, M.MAVLink_attitude_message(int(round(tr * 1000)), r, p, wrap(y), 0.0, 0.0, 0.0), tr)
        imu = M.MAVLink_highres_imu_message(int(round(tr * 1e6)), 0, 0, -9.8, *w, 0, 0, 0, 1013, 0, 0, 20, 0x3F, 0)
        feed(t, imu, tr)
        if k % 5 == 0:
            pp, vv = pos(tr)
            feed(t, M.MAVLink_local_position_ned_message(int(round(tr * 1000)), *pp, *vv), tr)
    return t


def test_gyro_at_interpolates_within_the_linear_interpolation_bound(tel):
    rng = np.random.default_rng(0)
    ts = rng.uniform(0.5, 9.9, 200)
    got = np.array([tel.gyro_at(OFFSET + t) for t in ts])
    want = rates(ts).T
    # |error| <= h^2/8 * max|w''| with h = 20 ms; max|w''| = 0.3 * (pi)^2 for the roll rate.
    bound = 0.02**2 / 8 * 0.3 * np.pi**2
    assert np.max(np.abs(got - want)) <= bound * 1.01
    assert tel.gyro_source_used == "highres_imu"


def test_gyro_samples_cover_the_interval(tel):
    t, w = tel.gyro_samples(OFFSET + 2.01, OFFSET + 2.13)
    assert t[0] <= OFFSET + 2.01 and t[-1] >= OFFSET + 2.13
    assert np.allclose(w, rates(t - OFFSET).T, atol=1e-6)


def test_look_ups_outside_the_buffer_are_refused(tel):
    assert tel.gyro_at(OFFSET + 10.0 + 0.2) is None  # beyond the newest sample + 50 ms
    assert tel.gyro_at(OFFSET - 1.0) is None
    pose = tel.pose_at(OFFSET + 11.0)
    assert not pose.valid and "after the newest" in pose.reason
    assert np.all(np.isnan(pose.p_ned_m))


def test_pose_at_interpolates_attitude_and_position(tel):
    rng = np.random.default_rng(1)
    for t in rng.uniform(0.5, 9.9, 50):
        pose = tel.pose_at(OFFSET + t)
        assert pose.valid
        err = np.linalg.norm(so3_log(euler_to_R(*euler(t)).T @ pose.R_ned_body))
        assert err < 2e-4  # geodesic interpolation across 20 ms of a smooth rotation
        p, v = pos(t)
        # LOCAL_POSITION_NED every 0.1 s: linear interpolation error <= h^2/8 * max|p''| (= 2 m/s^2).
        assert np.linalg.norm(pose.p_ned_m - p) <= 0.1**2 / 8 * 2.0 * 1.01
        assert np.linalg.norm(pose.v_ned_m_s - v) < 0.1**2 / 8 * 2.0 * 1.01


def test_nonsense_fields_are_rejected_and_leave_the_state_alone(tel):
    before = tel.state
    t = 10.01
    assert not feed(tel, M.MAVLink_attitude_message(int(t * 1000), math.nan, 0, 0, 0, 0, 0), t)
    assert not feed(tel, M.MAVLink_attitude_message(int(t * 1000), 0, 0, 0, 1e6, 0, 0), t)
    assert not feed(tel, M.MAVLink_local_position_ned_message(int(t * 1000), 1e9, 0, 0, 0, 0, 0), t)
    assert not feed(tel, M.MAVLink_global_position_int_message(int(t * 1000), 0, 0, 0, 0, 0, 0, 0, 0), t)
    assert not feed(tel, M.MAVLink_extended_sys_state_message(0, 77), t)
    assert tel.rejected["ATTITUDE"] == 2 and tel.rejected["LOCAL_POSITION_NED"] == 1
    assert tel.state.roll_rad == before.roll_rad
    assert np.array_equal(tel.state.p_ned_m, before.p_ned_m)


def test_units_of_the_other_messages():
    t = Telemetry(ClockSync())
    feed(t, M.MAVLink_scaled_imu_message(1000, 0, 0, -1000, 500, -250, 1000, 0, 0, 0, 2000), 1.0)
    assert np.allclose(t.state.gyro_rad_s, [0.5, -0.25, 1.0])  # SCALED_IMU gyro is mrad/s
    feed(t, M.MAVLink_global_position_int_message(1000, -353632610, 1491652300, 594000, 10000, 0, 0, 0, 0), 1.0)
    assert t.state.lat_deg == pytest.approx(-35.363261) and t.state.alt_amsl_m == pytest.approx(594.0)
    assert t.state.relative_alt_m == pytest.approx(10.0)
    ds = M.MAVLink_distance_sensor_message(1000, 20, 4000, 732, 0, 0, 25, 0, 0, 0, (0, 0, 0, 0), 100)
    feed(t, ds, 1.0)
    assert t.state.range_down_m == pytest.approx(7.32)
    far = M.MAVLink_distance_sensor_message(1010, 20, 4000, 4001, 0, 0, 25, 0, 0, 0, (0, 0, 0, 0), 1)
    feed(t, far, 1.01)
    assert t.state.range_down_m is None  # out of range is "no reading", not 40 m


def test_bad_gyro_source_is_a_configuration_error():
    with pytest.raises(ValueError, match="gyro_source"):
        Telemetry(ClockSync(), gyro_source="magic")
