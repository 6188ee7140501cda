"""Multicopter physics of the simulator against closed forms (no processes, no MAVLink)."""
import math

import numpy as np
import pytest

from mav_ssl.flow.gyro import integrate_rates
from mav_ssl.geometry import so3_log
from mav_ssl.sim.vehicle_model import GRAVITY_M_S2, MulticopterModel, Setpoint, VehicleConfig, World, sqrt_controller


def test_free_fall_with_linear_drag_matches_the_closed_form():
    cfg = VehicleConfig(drag_1_s=0.4)
    m = MulticopterModel(cfg, p0_ned=(0.0, 0.0, -50.0), rng=0)  # disarmed: no thrust
    dt, T = 1e-3, 2.0
    for _ in range(int(T / dt)):
        m.step(dt, None)
    k, g = cfg.drag_1_s, GRAVITY_M_S2
    v = g / k * (1 - math.exp(-k * T))
    z = -50.0 + g / k * T - g / k**2 * (1 - math.exp(-k * T))
    assert m.v_ned[2] == pytest.approx(v, abs=5e-3)
    assert m.p_ned[2] == pytest.approx(z, abs=1e-2)


def _hover(m, sp, seconds, dt=0.01):
    rec = []
    for _ in range(int(seconds / dt)):
        m.step(dt, sp)
        rec.append((m.t_s, m.p_ned, m.R_ned_body, m.w_body))
    return rec


def test_hovering_in_wind_leans_into_it_by_atan_of_drag_over_g():
    cfg = VehicleConfig(gyro_noise_rad_s=0.0)
    wind = 5.0  # m/s blowing toward north
    m = MulticopterModel(cfg, p0_ned=(0.0, 0.0, -10.0), wind_ned=(wind, 0.0, 0.0), rng=0)
    m.armed = True
    m.on_ground = False
    sp = Setpoint(xy_pos=np.zeros(2), z_pos=-10.0, yaw_rad=0.0)
    _hover(m, sp, 30.0)
    roll, pitch, yaw = m.euler()
    # Drag k*w north must be balanced by thrust tilted south: nose up by atan(k w / g).
    assert pitch == pytest.approx(math.atan(cfg.drag_1_s * wind / GRAVITY_M_S2), abs=2e-3)
    assert abs(roll) < 1e-3
    assert np.linalg.norm(m.p_ned - [0, 0, -10]) < 0.02  # the integrator holds position


def test_accelerating_tilts_and_the_gyros_integrate_to_the_attitude_change():
    cfg = VehicleConfig(gyro_noise_rad_s=0.0)
    m = MulticopterModel(cfg, p0_ned=(0.0, 0.0, -10.0), rng=0)
    m.armed, m.on_ground = True, False
    rec = _hover(m, Setpoint(xy_pos=np.array([10.0, 0.0]), z_pos=-10.0, yaw_rad=0.0), 4.0)
    pitches = [math.atan2(-R[2, 0], R[2, 2]) for _, _, R, _ in rec]
    assert min(pitches) < -math.radians(8)  # nose down to accelerate north (tilt = atan(a/g))
    # Each step turns the body at its rate w_k for the whole step [t_k - dt, t_k] (a zero-order
    # hold): as a sampled signal that rate belongs to the step's middle.
    t = np.array([r[0] for r in rec]) - 0.005
    w = np.array([r[3] for r in rec])
    i0, i1 = 20, 250
    est = integrate_rates(t, w, t[i0] + 0.005, t[i1] + 0.005)
    R0, R1 = rec[i0][2], rec[i1][2]
    # The body rates are the attitude's derivative: their integral is R0^T R1.
    assert np.linalg.norm(so3_log(est.R_b0_b1.T @ (R0.T @ R1))) < 5e-4
    assert np.linalg.norm(so3_log(R0.T @ R1)) > 0.05  # the interval holds a real rotation


def test_gyro_reads_truth_plus_bias_plus_noise():
    cfg = VehicleConfig(gyro_noise_rad_s=0.01, gyro_bias_rad_s=(0.02, -0.01, 0.005))
    m = MulticopterModel(cfg, rng=3)
    g = np.array([m.gyro() for _ in range(4000)])
    assert np.allclose(g.mean(0), cfg.gyro_bias_rad_s, atol=1e-3)
    assert np.allclose(g.std(0), 0.01, rtol=0.05)


def test_sqrt_controller_is_continuous_and_decelerates_at_the_limit():
    p, a = 1.0, 2.5
    edge = a / p**2
    assert sqrt_controller(edge - 1e-9, p, a) == pytest.approx(sqrt_controller(edge + 1e-9, p, a), abs=1e-6)
    for e in (5.0, 20.0, 80.0):
        v = sqrt_controller(e, p, a)
        dv_de = (sqrt_controller(e + 1e-4, p, a) - v) / 1e-4
        assert v * dv_de == pytest.approx(a, rel=1e-3)  # dv/dt = v dv/de = a along the approach
    assert sqrt_controller(-5.0, p, a) == -sqrt_controller(5.0, p, a)


def _box_world():
    ob = {"kind": "box", "n": 10.0, "e": 0.0, "half": (1.0, 1.0), "yaw": 0.0, "radius": 0.0,
          "bottom": 0.0, "top": 3.0}
    return World(lambda n, e: 0.0, [ob])


def test_landing_on_an_obstacle_top_and_contact_with_its_side_are_reported():
    cfg = VehicleConfig()
    w = _box_world()
    m = MulticopterModel(cfg, w, p0_ned=(10.0, 0.0, -6.0), rng=0)
    m.armed, m.on_ground = True, False
    for _ in range(2000):
        m.step(0.01, Setpoint(xy_pos=np.array([10.0, 0.0]), z_vel=0.5))
        if m.on_ground:
            break
    td = [d for k, d in m.events if k == "touchdown"]
    assert len(td) == 1 and td[0]["surface"] == 0
    assert td[0]["p_ned"][2] == pytest.approx(-3.0 - cfg.leg_m)
    m2 = MulticopterModel(cfg, w, p0_ned=(0.0, 0.0, -1.5), rng=0)
    m2.armed, m2.on_ground = True, False
    for _ in range(1500):
        m2.step(0.01, Setpoint(xy_pos=np.array([10.0, 0.0]), z_pos=-1.5))
    contacts = [d for k, d in m2.events if k == "contact"]
    assert len(contacts) == 1 and contacts[0]["obstacle"] == 0
    # First touch when the footprint disc (radius) reaches the box face at N = 9.
    assert contacts[0]["p_ned"][0] == pytest.approx(9.0 - cfg.radius_m, abs=0.06)
