"""Flight generator: the gyro is the derivative of the attitude, tilt follows acceleration."""
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from mav_ssl.camera import Plane
from mav_ssl.geometry import R_to_euler, so3_exp, so3_log
from mav_ssl.sim import add_gyro_noise, make_flight
from mav_ssl.sim.flight import GRAVITY_M_S2


def integrate_gyro(imu_t, gyro, t0, t1, step_s=2e-4):
    """R_b0_b1 from body rates: cubic-spline rates, midpoint-rule exponential steps of 0.2 ms
    (an independent integrator; its error is O(h²), ~1e-8 rad here), composed in order."""
    spline = CubicSpline(imu_t, gyro, axis=0)
    n = int(np.ceil((t1 - t0) / step_s))
    edges = np.linspace(t0, t1, n + 1)
    mids = 0.5 * (edges[1:] + edges[:-1])
    R = so3_exp(spline(mids) * np.diff(edges)[:, None])  # (n, 3, 3), step k maps b_{k+1} to b_k
    while len(R) > 1:  # ordered product R_0 R_1 ... R_{n-1}, pairwise
        if len(R) % 2:
            R = np.concatenate([R, np.eye(3)[None]])
        R = R[0::2] @ R[1::2]
    return R[0]


@pytest.mark.parametrize(
    "kind, kw",
    [
        ("lateral", dict(speed_m_s=3.0, heading_deg=30.0)),
        ("hover_rotation", dict(rotation_deg=10.0)),
        ("descent", dict(descent_m_s=0.8, speed_m_s=0.2)),
    ],
)
def test_gyro_integrates_back_to_the_attitude(kind, kw):
    f = make_flight(kind, height_m=6.0, duration_s=2.0, wobble_deg=3.0, rng=3, **kw)
    assert np.abs(f.gyro_rad_s).max() > 0.1  # something to integrate
    for i, j in [(0, 10), (5, 45), (20, 60)]:
        R_rel = integrate_gyro(f.imu_t_s, f.gyro_rad_s, f.t_s[i], f.t_s[j])
        truth = f.R_ned_body[i].T @ f.R_ned_body[j]
        err = np.linalg.norm(so3_log(R_rel.T @ truth))
        assert err < 2e-5, (kind, i, j, err)
    # a wrong convention (world-frame rates, or the inverse rotation) would not pass
    R_bad = integrate_gyro(f.imu_t_s, -f.gyro_rad_s, f.t_s[0], f.t_s[30])
    assert np.linalg.norm(so3_log(R_bad.T @ (f.R_ned_body[0].T @ f.R_ned_body[30]))) > 1e-3


def test_imu_times_never_coincide_with_frame_times_and_cover_them():
    f = make_flight("hover", height_m=3.0, duration_s=3.0, fps=30, imu_hz=200, rng=0)
    gap = np.min(np.abs(f.imu_t_s[:, None] - f.t_s[None, :]))
    assert gap > 1e-4
    assert f.imu_t_s[0] < f.t_s[0] and f.imu_t_s[-1] > f.t_s[-1]
    assert np.allclose(np.diff(f.imu_t_s), 1 / 200) and np.allclose(np.diff(f.t_s), 1 / 30)
    assert len(f.t_s) == 91
    with pytest.raises(ValueError):
        make_flight("hover", height_m=3.0, duration_s=1.0, fps=100, imu_hz=100)


def test_tilt_follows_acceleration_and_drag():
    # no wobble: constant speed; the thrust only cancels gravity and rotor drag: tan θ = c_d v / g
    v, cd = 3.0, 0.3
    f = make_flight("lateral", height_m=5.0, speed_m_s=v, heading_deg=0.0, duration_s=1.0, wobble_deg=0.0, drag_1_s=cd, rng=1)
    # body z (down) leans back against the motion (the nose pitches down): z ∝ (-c_d v, 0, g)
    z_expected = np.array([-cd * v, 0.0, GRAVITY_M_S2]) / np.hypot(cd * v, GRAVITY_M_S2)
    np.testing.assert_allclose(f.R_ned_body[:, :, 2], np.broadcast_to(z_expected, (len(f.t_s), 3)), atol=1e-12)
    _, pitch, _ = R_to_euler(f.R_ned_body)
    assert np.all(pitch < -0.09)
    np.testing.assert_allclose(f.v_ned, [[v, 0.0, 0.0]] * len(f.t_s), atol=1e-12)
    # with wobble: body z is along -(a - g + c_d v) at every frame, a from the sampled positions
    f = make_flight("lateral", height_m=5.0, speed_m_s=1.5, heading_deg=70.0, duration_s=1.0, fps=1000, imu_hz=1234,
                    wobble_deg=4.0, drag_1_s=cd, rng=2)
    dt = 1e-3
    acc = (f.p_ned[2:] - 2 * f.p_ned[1:-1] + f.p_ned[:-2]) / dt**2
    vel = (f.p_ned[2:] - f.p_ned[:-2]) / (2 * dt)
    np.testing.assert_allclose(vel, f.v_ned[1:-1], atol=1e-4)
    thrust = acc - np.array([0.0, 0.0, GRAVITY_M_S2]) + cd * vel
    z_body = f.R_ned_body[1:-1, :, 2]
    cosang = np.sum(z_body * -thrust, axis=1) / np.linalg.norm(thrust, axis=1)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 0.01
    tilt = np.degrees(np.arccos(f.R_ned_body[:, 2, 2]))
    assert 0.5 < tilt.max() < 4.0 + np.degrees(np.arctan(cd * 1.5 / GRAVITY_M_S2)) + 0.5
    # the wobble is in the 0.3-3 Hz band: the tilt changes, but not at frame rate
    assert tilt.std() > 0.1


def test_kinds_move_as_named():
    plane = Plane.sloped(0.15, -0.1, 2.0)
    start = (5.0, 3.0)
    lat = make_flight("lateral", height_m=4.0, speed_m_s=2.0, heading_deg=90.0, duration_s=3.0, start_ne_m=start,
                      scenario_plane=plane, rng=0)
    assert lat.height_above_ground_m[0] == pytest.approx(4.0, abs=1e-9)
    assert -lat.p_ned[0, 2] == pytest.approx(plane.altitude_at(*start) + 4.0, abs=1e-9)
    np.testing.assert_allclose(lat.p_ned[-1, :2] - lat.p_ned[0, :2], [0.0, 6.0], atol=0.2)
    _, _, yaw = R_to_euler(lat.R_ned_body)
    np.testing.assert_allclose(yaw, np.pi / 2, atol=np.radians(3.0))  # nose along the heading, slow yaw
    # constant altitude over sloped ground: the height above ground follows the slope (-0.1 per m east)
    assert lat.height_above_ground_m[-1] == pytest.approx(4.0 + 0.1 * 6.0, abs=0.1)

    des = make_flight("descent", height_m=6.0, descent_m_s=1.0, duration_s=4.0, rng=0)
    assert des.height_above_ground_m[-1] == pytest.approx(2.0, abs=0.05)
    assert 0.02 < np.linalg.norm(des.p_ned[-1, :2] - des.p_ned[0, :2]) < 1.0  # small lateral drift
    with pytest.raises(ValueError, match="0.3 m"):
        make_flight("descent", height_m=2.0, descent_m_s=1.0, duration_s=4.0)

    rot = make_flight("hover_rotation", height_m=3.0, duration_s=4.0, rotation_deg=8.0, rng=5)
    assert np.array_equal(rot.p_ned, np.broadcast_to(rot.p_ned[0], rot.p_ned.shape))  # pure rotation
    angles = np.degrees(np.array(R_to_euler(rot.R_ned_body)))
    assert np.all(np.abs(angles) <= 1.25 * 8.0 + 1e-9) and np.all(np.ptp(angles, axis=1) > 1.5 * 8.0)

    hov = make_flight("hover", height_m=3.0, duration_s=4.0, wobble_deg=1.0, rng=5)
    assert np.abs(hov.p_ned - hov.p_ned[0]).max() < 0.1
    assert np.degrees(np.arccos(hov.R_ned_body[:, 2, 2])).max() < 1.5
    with pytest.raises(ValueError, match="kind"):
        make_flight("loop", height_m=3.0, duration_s=1.0)
    with pytest.raises(ValueError, match="height_m"):
        make_flight("hover", height_m=-1.0, duration_s=1.0)


def test_flights_are_seeded():
    a = make_flight("lateral", height_m=5.0, speed_m_s=1.0, duration_s=1.0, rng=11)
    b = make_flight("lateral", height_m=5.0, speed_m_s=1.0, duration_s=1.0, rng=11)
    c = make_flight("lateral", height_m=5.0, speed_m_s=1.0, duration_s=1.0, rng=12)
    np.testing.assert_array_equal(a.R_ned_body, b.R_ned_body)
    np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
    assert not np.array_equal(a.R_ned_body, c.R_ned_body)


def test_add_gyro_noise_statistics():
    f = make_flight("hover", height_m=3.0, duration_s=60.0, fps=10, imu_hz=400, rng=0)
    noisy = add_gyro_noise(f, noise_rad_s=0.003, bias_rad_s=0.005, rng=4)
    err = noisy.gyro_rad_s - f.gyro_rad_s
    bias = np.array(noisy.params["gyro_bias_rad_s"])
    m = len(err)
    np.testing.assert_allclose(err.mean(axis=0), bias, atol=4 * 0.003 / np.sqrt(m))
    np.testing.assert_allclose(err.std(axis=0), 0.003, rtol=0.03)
    assert np.abs(np.corrcoef(err[1:, 0] - bias[0], err[:-1, 0] - bias[0])[0, 1]) < 0.03  # white
    assert np.all(np.abs(bias) < 4 * 0.005) and np.any(np.abs(bias) > 1e-4)
    # the truth and the rest of the flight are untouched; seeded
    np.testing.assert_array_equal(noisy.R_ned_body, f.R_ned_body)
    np.testing.assert_array_equal(add_gyro_noise(f, rng=4).gyro_rad_s, noisy.gyro_rad_s)
    assert "gyro_bias_rad_s" not in f.params
    # biases over many seeds have the stated spread
    biases = np.array([add_gyro_noise(f, 0.0, 0.005, rng=s).params["gyro_bias_rad_s"] for s in range(200)])
    assert biases.std() == pytest.approx(0.005, rel=0.1)
