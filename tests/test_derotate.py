"""Gyro integration against closed-form attitudes; derotation against pure rotation."""
import numpy as np
import pytest

from mav_ssl.camera import CameraModel
from mav_ssl.flow import (
    FlowTracks,
    GyroBuffer,
    RotationEstimate,
    camera_rotation,
    derotate,
    derotate_small_angle,
    integrate_rates,
    rotation_homography,
    rotation_prior_homography,
)
from mav_ssl.geometry import euler_to_R, so3_exp, so3_log


def _angle(R):
    return float(np.linalg.norm(so3_log(R)))


# --- integrate_rates ---------------------------------------------------------------------------
def test_constant_rate_is_integrated_exactly():
    w = np.array([0.7, -1.3, 2.1])
    t = np.arange(-0.1, 1.0, 1 / 200) + 0.0013
    est = integrate_rates(t, np.tile(w, (len(t), 1)), 0.2, 0.2 + 1 / 30)
    assert est.valid and est.reason == ""
    np.testing.assert_allclose(est.R_b0_b1, so3_exp(w / 30), atol=1e-14)


def _attitude(t):
    """A closed-form tumbling attitude R_ned_body(t) with non-commuting axes."""
    return euler_to_R(0.4 * np.sin(2 * np.pi * 0.9 * t + 0.3), 0.3 * np.sin(2 * np.pi * 1.3 * t),
                      0.8 * np.sin(2 * np.pi * 0.5 * t + 1.0))


def _body_rates(t, eps=1e-6):
    """Body rates of _attitude: vee(Rᵀ dR/dt), dR/dt by central differences (error ~1e-11)."""
    R = _attitude(t)
    dR = (_attitude(t + eps) - _attitude(t - eps)) / (2 * eps)
    W = np.swapaxes(R, -1, -2) @ dR
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)


def _max_error(rate_hz):
    t_gyro = np.arange(0.0, 2.0, 1 / rate_hz) + 0.37 / rate_hz
    rates = _body_rates(t_gyro)
    errs = []
    for t0 in np.arange(0.1, 1.8, 1 / 30) + 0.004:
        t1 = t0 + 1 / 30
        est = integrate_rates(t_gyro, rates, t0, t1)
        assert est.valid and est.n_samples >= 2
        truth = _attitude(t0).T @ _attitude(t1)
        errs.append(_angle(truth.T @ est.R_b0_b1))
    return max(errs)


def test_sinusoidal_attitude_from_offset_gyro_samples():
    # Rates (up to ~3 rad/s) sampled at 200 Hz at times offset from the 30 Hz frame times: the
    # integrated rotation between frames matches the closed-form change R(t0)ᵀ R(t1)...
    e200 = _max_error(200.0)
    assert e200 < 2.5e-5  # rad: 0.009 px at f = 343 px
    # ...the error is that of linear interpolation of the rates: second order in the gyro period.
    e400 = _max_error(400.0)
    assert 3.0 < e200 / e400 < 5.0
    # Holding the frame-time rate over the interval (no interpolation) is far worse.
    naive = _angle((_attitude(0.5).T @ _attitude(0.5 + 1 / 30)).T @ so3_exp(_body_rates(0.5) / 30))
    assert naive > 100 * e200


def test_interval_outside_the_samples_is_invalid_within_margin_valid():
    t = np.arange(0.0, 1.0, 0.005)
    w = np.tile([0.1, 0.2, 0.3], (len(t), 1))
    late = integrate_rates(t, w, 0.98, 1.2)
    assert not late.valid and "do not cover" in late.reason
    np.testing.assert_array_equal(late.R_b0_b1, np.eye(3))
    early = integrate_rates(t, w, -0.5, 0.1)
    assert not early.valid
    near = integrate_rates(t, w, 0.98, t[-1] + 0.005)  # within the 10 ms margin: rate held
    assert near.valid
    np.testing.assert_allclose(near.R_b0_b1, so3_exp(w[0] * (t[-1] + 0.005 - 0.98)), atol=1e-14)


def test_bad_samples_and_intervals():
    t = np.arange(0.0, 1.0, 0.005)
    w = np.tile([0.1, 0.2, 0.3], (len(t), 1))
    w_nan = w.copy()
    w_nan[100] = np.nan  # t = 0.5
    assert not integrate_rates(t, w_nan, 0.48, 0.52).valid
    assert integrate_rates(t, w_nan, 0.1, 0.2).valid  # a bad sample elsewhere does not matter
    t_bad = t.copy()
    t_bad[50] = t_bad[49]
    assert "not finite and increasing" in integrate_rates(t_bad, w, 0.1, 0.2).reason
    assert "backwards" in integrate_rates(t, w, 0.3, 0.2).reason
    assert not integrate_rates(t, w, np.nan, 0.2).valid
    assert not integrate_rates(t[:0], w[:0], 0.1, 0.2).valid
    same = integrate_rates(t, w, 0.3, 0.3)
    assert same.valid and np.array_equal(same.R_b0_b1, np.eye(3))
    with pytest.raises(ValueError, match="rates_rad_s"):
        integrate_rates(t, w[:, :2], 0.1, 0.2)


# --- GyroBuffer --------------------------------------------------------------------------------
def test_gyro_buffer_matches_integrate_rates_and_interpolates():
    t = np.arange(0.0, 1.0, 1 / 200) + 0.001
    w = _body_rates(t)
    buf = GyroBuffer(max_age_s=2.0)
    for ti, wi in zip(t, w):
        assert buf.add(ti, wi)
    assert len(buf) == len(t)
    est = buf.integrate(0.3, 0.3 + 1 / 30)
    ref = integrate_rates(t, w, 0.3, 0.3 + 1 / 30)
    np.testing.assert_array_equal(est.R_b0_b1, ref.R_b0_b1)
    # Linear interpolation: halfway between two samples is their mean.
    np.testing.assert_allclose(buf.rates_at((t[10] + t[11]) / 2), (w[10] + w[11]) / 2, rtol=1e-12)
    assert np.all(np.isnan(buf.rates_at(5.0)))


def test_gyro_buffer_rejects_bad_samples_and_counts_them():
    buf = GyroBuffer()
    assert buf.integrate(0.0, 0.1).reason == "no gyro samples"
    assert buf.add(0.0, [0.0, 0.0, 0.1])
    assert not buf.add(0.01, [np.nan, 0.0, 0.0])
    assert not buf.add(0.0, [0.0, 0.0, 0.2])  # not after the newest
    assert not buf.add(-1.0, [0.0, 0.0, 0.2])
    assert buf.add(0.02, [0.0, 0.0, 0.1])
    assert len(buf) == 2
    assert buf.rejected == {"non-finite": 1, "time not increasing": 2}
    assert "backwards" in buf.integrate(0.02, 0.01).reason
    assert not buf.integrate(np.nan, 0.01).valid
    np.testing.assert_allclose(buf.integrate(0.0, 0.02).R_b0_b1, so3_exp(np.array([0.0, 0.0, 0.002])), atol=1e-15)


def test_gyro_buffer_forgets_old_samples_but_keeps_recent_ones():
    buf = GyroBuffer(max_age_s=1.0)
    rate = np.array([0.0, 0.3, 0.0])
    for ti in np.arange(0.0, 30.0, 1 / 200):
        buf.add(ti, rate)
    assert len(buf) <= 2 * 1.0 * 200 + 256  # bounded, not 6000
    assert buf.t_s[0] >= 30.0 - 1.0 - 256 / 200  # old samples gone
    assert not buf.integrate(1.0, 1.1).valid
    recent = buf.integrate(29.5, 29.6)
    assert recent.valid
    np.testing.assert_allclose(recent.R_b0_b1, so3_exp(rate * 0.1), atol=1e-12)


# --- derotation --------------------------------------------------------------------------------
def _scene(rng, n=150):
    """Static points in front of camera 0 at random depths, seen inside the image."""
    xy = rng.uniform([-0.4, -0.3], [0.4, 0.3], (n, 2))
    z = rng.uniform(1.0, 8.0, n)
    return np.concatenate([xy * z[:, None], z[:, None]], 1)


def _tracks(camera, P_c0, R_c0_c1, t_c0_c1=np.zeros(3)):
    """Raw (distorted) pixels of static points before/after the camera moves by (R, t) (c0 frame)."""
    P_c1 = (P_c0 - t_c0_c1) @ R_c0_c1  # R_c0_c1ᵀ (P - t), row-wise
    uv0, f0 = camera.project(P_c0)
    uv1, f1 = camera.project(P_c1)
    assert f0.all() and f1.all()
    return FlowTracks(uv0, uv1, uv1 - uv0, np.zeros(len(uv0), np.float32),
                      len(uv0), 1.0, 1.0 + 1 / 30, True, "")


CAMS = [
    CameraModel.default(),
    CameraModel.from_fov(dist=np.array([-0.12, 0.02, 0.0008, -0.0005, 0.0])),
    CameraModel.from_fov(R_body_cam=euler_to_R(0.0, -0.3, 0.1) @ CameraModel.default().R_body_cam),
]


@pytest.mark.parametrize("camera", CAMS, ids=["default", "distorted", "tilted-mount"])
def test_pure_rotation_is_removed_exactly(camera):
    rng = np.random.default_rng(0)
    for _ in range(5):
        R_b0_b1 = so3_exp(rng.normal(size=3) * 0.12)  # ~12° per axis: far beyond small angles
        P = _scene(rng)
        tracks = _tracks(camera, P, camera_rotation(R_b0_b1, camera.R_body_cam))
        assert np.abs(tracks.flow_px).max() > 10.0
        d = derotate(tracks, R_b0_b1, camera)
        assert d.valid
        np.testing.assert_allclose(d.flow_px, 0.0, atol=1e-8)
        np.testing.assert_allclose(d.points0_px, camera.undistort_points(tracks.points0_px), atol=1e-12)
        np.testing.assert_allclose(d.rotation_rad, so3_log(camera_rotation(R_b0_b1, camera.R_body_cam)),
                                   atol=1e-12)


@pytest.mark.parametrize("camera", CAMS[:2], ids=["default", "distorted"])
def test_rotation_plus_translation_leaves_the_translational_flow(camera):
    rng = np.random.default_rng(1)
    R_b0_b1 = so3_exp(np.array([0.05, -0.08, 0.2]))
    R_c0_c1 = camera_rotation(R_b0_b1, camera.R_body_cam)
    t = np.array([0.05, -0.02, 0.03])
    P = _scene(rng)
    d = derotate(_tracks(camera, P, R_c0_c1, t), R_b0_b1, camera)
    # Truth: the same translation with camera 0's orientation, in ideal pixels.
    ideal = CameraModel(K=camera.K, R_body_cam=camera.R_body_cam)
    uv0, _ = ideal.project(P)
    uv1, _ = ideal.project(P - t)
    np.testing.assert_allclose(d.flow_px, uv1 - uv0, atol=1e-8)


def test_rotation_homography_maps_camera1_pixels_to_camera0_orientation():
    cam = CameraModel.default()
    R = so3_exp(np.array([0.1, 0.2, -0.3]))
    H = rotation_homography(cam.K, R)
    np.testing.assert_allclose(H, cam.K @ R @ np.linalg.inv(cam.K))
    ray1 = np.array([0.1, -0.05, 1.0])  # direction in camera 1
    p1 = cam.K @ ray1
    p0 = cam.K @ (R @ ray1)
    q = H @ p1
    np.testing.assert_allclose(q[:2] / q[2], p0[:2] / p0[2], atol=1e-12)


def test_rotation_prior_predicts_where_pure_rotation_moves_pixels():
    cam = CameraModel.default()
    rng = np.random.default_rng(4)
    R_b0_b1 = so3_exp(np.array([0.1, -0.05, 0.2]))
    tracks = _tracks(cam, _scene(rng), camera_rotation(R_b0_b1, cam.R_body_cam))
    H = rotation_prior_homography(R_b0_b1, cam)
    q = tracks.points0_px @ H[:, :2].T + H[:, 2]
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], tracks.points1_px, atol=1e-9)
    assert rotation_prior_homography(RotationEstimate(np.eye(3), 0, 1, 0, False, "x"), cam) is None


def test_small_angle_shortcut_is_a_worse_baseline_for_large_rotations():
    cam = CameraModel.default()
    rng = np.random.default_rng(2)
    P = _scene(rng)
    prev = 0.0
    for mag in (0.002, 0.02, 0.1, 0.25):
        rv = np.array([0.6, -0.8, 0.0]) * mag  # roll/pitch only: what the shortcut models
        R_b0_b1 = so3_exp(rv)
        tracks = _tracks(cam, P, camera_rotation(R_b0_b1, cam.R_body_cam))
        exact = np.sqrt(np.mean(np.sum(derotate(tracks, R_b0_b1, cam).flow_px ** 2, 1)))
        rough = np.sqrt(np.mean(np.sum(derotate_small_angle(tracks, R_b0_b1, cam).flow_px ** 2, 1)))
        raw = np.sqrt(np.mean(np.sum(tracks.flow_px ** 2, 1)))
        assert exact < 1e-8
        assert rough < 0.15 * raw  # it does remove most of a small rotation...
        assert rough > prev  # ...but its error grows with the angle
        prev = rough
    assert prev > 5.0  # ~14°: pixels of residual flow left
    # Yaw (rotation about the optical axis for a downward camera) is ignored entirely.
    R_yaw = so3_exp(np.array([0.0, 0.0, 0.1]))
    tracks = _tracks(cam, P, camera_rotation(R_yaw, cam.R_body_cam))
    np.testing.assert_allclose(derotate_small_angle(tracks, R_yaw, cam).flow_px,
                               cam.undistort_points(tracks.points1_px) - tracks.points0_px, atol=1e-9)


def test_invalid_inputs_propagate_reasons():
    cam = CameraModel.default()
    bad_tracks = FlowTracks.invalid("black frame: mean grey 3.0 < 10", 0.0, 0.1)
    d = derotate(bad_tracks, np.eye(3), cam)
    assert not d.valid and d.reason == "black frame: mean grey 3.0 < 10"
    rng = np.random.default_rng(3)
    tracks = _tracks(cam, _scene(rng, 20), np.eye(3))
    bad_gyro = RotationEstimate(np.eye(3), 1.0, 1.03, 0, False, "no gyro samples")
    d = derotate(tracks, bad_gyro, cam)
    assert not d.valid and d.reason == "gyro: no gyro samples"
    assert not derotate(tracks, np.full((3, 3), np.nan), cam).valid
    good = RotationEstimate(np.eye(3), 1.0, 1.03, 5, True, "")
    assert derotate(tracks, good, cam).valid
    with pytest.raises(ValueError, match="R_b0_b1"):
        derotate(tracks, np.eye(2), cam)
