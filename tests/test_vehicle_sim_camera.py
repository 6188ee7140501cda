"""Camera in the loop: frames rendered from the autopilot's pose telemetry, against the true pose."""
import math

import numpy as np
import pytest

from firmware_bridge import Bridge
from mav_ssl.geometry import euler_to_R
from mav_ssl.sim.camera_loop import CameraInTheLoop
from mav_ssl.sim.render import raycast
from mav_ssl.sim.scenario import load_scenario
from mav_ssl.sim.vehicle import _rangefinder
from mav_ssl.sim.vehicle_process import SimProcess


def test_frames_are_rendered_at_the_vehicles_true_pose():
    scenario = load_scenario("flat_grass")
    yaw = math.radians(90.0)
    with SimProcess(speedup=4, ekf_delay_s=1, scenario="flat_grass", extra_args=["--start", "0,0,90"]) as sim, \
            Bridge(sim.conn) as b:
        assert b.connect(timeout_s=10).ok
        assert b.wait_until(lambda: b.state.p_ned_m is not None, 10)
        assert b.arm_and_takeoff(10.0).accepted
        # Settled on the takeoff point (1 cm at 10 m would already shift the image edge by 0.16 px).
        assert b.wait_until(lambda: abs(b.state.p_ned_m[2] + 10.12) < 0.002 and abs(b.state.v_ned_m_s[2]) < 0.005, 20)
        cam = CameraInTheLoop(b, scenario, fps=10.0, noise=False, rng=0)
        frames = [cam.read() for _ in range(4)]
    assert all(f is not None and f.pose.valid for f in frames)
    dt = np.diff([f.t_s for f in frames])
    assert np.allclose(dt, 0.1, atol=1e-9) and [f.index for f in frames] == [0, 1, 2, 3]
    # The vehicle hovers at its takeoff point, level, heading east: render that truth independently.
    truth = cam.renderer.render_pose(np.array([0.0, 0.0, -10.12]), euler_to_R(0.0, 0.0, yaw), noise=False).image
    wrong_yaw = cam.renderer.render_pose(np.array([0.0, 0.0, -10.12]), euler_to_R(0.0, 0.0, 0.0), noise=False).image
    for f in frames:
        assert f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8
        assert np.mean(np.abs(f.image.astype(int) - truth)) < 1.0
    assert np.mean(np.abs(frames[0].image.astype(int) - wrong_yaw)) > 8.0  # the check can tell headings apart
    assert np.allclose(frames[-1].pose.p_ned_m, [0, 0, -10.12], atol=0.003)


def test_rangefinder_fast_path_equals_the_full_raycast():
    scenario = load_scenario("obstacle_field")
    ray = _rangefinder(scenario, raycast)
    rng = np.random.default_rng(0)
    hits = 0
    obs = scenario.obstacles
    for k in range(200):
        ob = obs[k % len(obs)]  # above an obstacle, give or take 1 m: hits, edges and misses
        o = np.array([ob.north_m + rng.uniform(-1, 1), ob.east_m + rng.uniform(-1, 1),
                      -(ob.height_m + rng.uniform(0.5, 8))])
        d = np.array([rng.normal(0, 0.15), rng.normal(0, 0.15), 1.0])
        full, ids = raycast(scenario, o, d)
        assert ray(o, d) == pytest.approx(float(full[0]), abs=1e-9)
        hits += int(ids[0] >= 0)
    assert 40 < hits < 190  # hits and misses both: the pre-selection is exercised
