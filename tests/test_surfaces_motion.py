"""Surfaces motion cue: ground homography against the renderer's true ground flow, FOE check,
similarity, per-superpixel confidence."""
import numpy as np
import pytest

from mav_ssl.camera import CameraModel, Plane, camera_pose
from mav_ssl.geometry import euler_to_R
from mav_ssl.surfaces.motion import (foe_check, ground_homography, homography_from_poses, homography_map,
                                     motion_cue, patch_similarity, plane_in_camera, relative_pose, track_corners)


def _true_ground_flow(res0, camera, R1, c1):
    pts = res0.points_ned.reshape(-1, 3).astype(np.float64)
    ground = res0.obstacle_id.ravel() == -1
    uv, front = camera.project_ned(pts[ground], R1, c1)
    return ground, uv, front


@pytest.mark.parametrize("which", ["forward_robot", "downward_mav"])
def test_homography_predicts_the_renderers_true_ground_flow(which):
    from mav_ssl.eval.surfaces import forward_camera
    from mav_ssl.sim.render import Renderer
    from mav_ssl.sim.scenario import load_scenario

    if which == "forward_robot":
        sc = load_scenario("corridor")
        cam = forward_camera()
        p0, Rb0 = np.array([6.0, 0.1, -0.4]), euler_to_R(0.0, 0.0, np.radians(4.0))
        p1, Rb1 = p0 + np.array([0.09, 0.01, 0.0]), euler_to_R(0.0, 0.0, np.radians(5.0))
    else:
        sc = load_scenario("landing_field_surfaces")
        cam = CameraModel.default()
        p0, Rb0 = np.array([-10.0, 2.0, -7.0]), euler_to_R(0.03, -0.02, 1.0)
        p1, Rb1 = p0 + np.array([0.3, -0.2, 0.05]), euler_to_R(0.035, -0.01, 1.02)
    ren = Renderer(sc, cam, rng=0)
    R0, c0 = camera_pose(p0, Rb0, cam)
    R1, c1 = camera_pose(p1, Rb1, cam)
    res0 = ren.render(R0, c0, noise=False)
    ground, uv_true, front = _true_ground_flow(res0, cam, R1, c1)
    assert ground.mean() > 0.3 and front.all()
    H = homography_from_poses(cam, R0, c0, R1, c1, sc.ground_plane)
    mx, my = homography_map(H, cam.width_px, cam.height_px)
    pred = np.stack([mx.ravel(), my.ravel()], 1)[ground]
    err = np.linalg.norm(pred - uv_true, axis=1)
    # the renderer's hit points are float32 (~1e-6 relative): the prediction is exact to that level
    assert np.median(err) < 2e-3 and err.max() < 5e-2
    # and the flow is not trivial: ground moved several pixels
    u, v = np.meshgrid(np.arange(cam.width_px), np.arange(cam.height_px))
    moved = np.linalg.norm(uv_true - np.stack([u.ravel(), v.ravel()], 1)[ground], axis=1)
    assert np.median(moved) > 2.0


def test_ground_homography_closed_form_and_plane_in_camera():
    cam = CameraModel.default()
    R = euler_to_R(0.01, 0.02, 0.03)
    c = np.array([0.2, -0.1, 0.05])
    n = np.array([0.0, 0.0, 1.0])
    H = ground_homography(cam.K, R, c, n, 5.0)
    X = np.array([[0.7, -0.4, 5.0], [-1.0, 1.2, 5.0]])  # on the plane z = 5 in camera 0
    uv0, _ = cam.project(X)
    uv1, _ = cam.project((X - c) @ R)  # R^T (X - c)
    p = np.c_[uv0, np.ones(2)] @ H.T
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], uv1, atol=1e-9)
    # a downward camera 7 m above flat ground: normal along +z, distance 7
    R_ned_cam, c_ned = camera_pose(np.array([0, 0, -7.0]), np.eye(3), cam)
    n_c, h = plane_in_camera(Plane.flat(), R_ned_cam, c_ned)
    np.testing.assert_allclose(n_c, [0, 0, 1], atol=1e-12)
    assert h == pytest.approx(7.0)
    with pytest.raises(ValueError, match="h_m"):
        ground_homography(cam.K, R, c, n, 0.0)


def _textured(rng, h=240, w=320):
    import cv2

    img = rng.normal(128, 40, (h, w)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5) * 2 - 128, 0, 255).astype(np.uint8)


def test_foe_check_accepts_translation_and_rejects_rotation():
    import cv2

    rng = np.random.default_rng(0)
    cam = CameraModel.default()
    g0 = _textured(rng)
    # frame 1 of a plane at 5 m in front of the camera, camera moving forward + right: exact homography
    t = np.array([0.05, 0.0, 0.25])
    H = ground_homography(cam.K, np.eye(3), t, np.array([0, 0, 1.0]), 5.0)
    g1 = cv2.warpPerspective(g0, H, (320, 240), flags=cv2.INTER_LINEAR)
    p0, p1 = track_corners(g0, g1)
    ok = foe_check(p0, p1, cam, t)
    assert ok.valid, ok.reason
    assert ok.angle_deg < 3.0
    # the same flow judged against another expected direction fails
    assert not foe_check(p0, p1, cam, np.array([0.0, 1.0, 0.2])).valid
    # an unexpected 1.5° rotation on top of the translation fails
    Rb = euler_to_R(np.radians(1.5), 0.0, 0.0)
    H2 = cam.K @ Rb.T @ np.linalg.inv(cam.K) @ H
    g2 = cv2.warpPerspective(g0, H2, (320, 240), flags=cv2.INTER_LINEAR)
    q0, q1 = track_corners(g0, g2)
    bad = foe_check(q0, q1, cam, t)
    assert not bad.valid and bad.reason
    # ... unless the rotation is known (then it is removed before the check)
    assert foe_check(q0, q1, cam, t, R_c0_c1=Rb).valid


def test_similarity_and_zeta_separate_moving_patch_from_ground():
    """Frame 1 = frame 0 shifted by the predicted motion, except a square that moved differently:
    that square's pixels are inconsistent, the rest agree; a flat square gives no evidence."""
    rng = np.random.default_rng(1)
    g0 = _textured(rng)
    shift = 6.0
    u, v = np.meshgrid(np.arange(320, dtype=np.float32), np.arange(240, dtype=np.float32))
    mx, my = u + shift, v  # predicted: everything moves 6 px right
    g1 = np.roll(g0, int(shift), axis=1)
    # an "obstacle" square that moved 10 px instead of 6 (parallax)
    g1[80:140, 100:160] = np.roll(g0, 10, axis=1)[80:140, 100:160]
    g0_flat = g0.copy()
    g0_flat[150:200, 200:260] = 128  # textureless region in frame 0
    g1[150:200, 206:266] = 128
    labels = np.full((240, 320), 3)  # 3: the rest (borders, edges of the squares)
    labels[10:70, 10:90] = 0  # plain textured ground, away from everything
    labels[80:140, 94:154] = 1  # frame-0 pixels whose prediction lands in the square
    labels[154:196, 204:256] = 2  # the flat square's interior (patch windows of radius 3 stay inside)
    cue = motion_cue(g0_flat, g1, mx.astype(np.float32), my.astype(np.float32), labels, 4, threshold=4.0, sigma_min=6.0)
    assert cue.valid
    assert cue.zeta[0] > 0.9 and cue.inconsistent[0] < 0.05
    assert cue.inconsistent[1] > 0.5 and cue.zeta[1] < 0.3
    assert abs(cue.evidence[2]) < 0.05  # flat: neither
    with pytest.raises(ValueError, match="sigma_min"):
        motion_cue(g0, g1, mx, my, labels, 4, threshold=8.0, sigma_min=6.0)
    s, tex = patch_similarity(g0, g0)
    np.testing.assert_allclose(s, tex, rtol=1e-3, atol=1e-2)  # identical patches: ncc = 1


def test_flowfit_motion_cue_is_reproducible_for_a_seed():
    # the downward camera's cue goes through the planar fit's RANSAC: with the same seed it must be
    # the same cue, run after run (an unseeded RANSAC made the evaluation's motion figures drift)
    from mav_ssl.eval.surfaces import make_pairs, motion_for_pair
    from mav_ssl.surfaces.pipeline import describe

    cam, plane, pairs = make_pairs("landing_field_surfaces", "test", 3, 0)
    for i, p in enumerate(pairs):
        f = describe(p.image0)
        a, _ = motion_for_pair(p, cam, plane, f.superpixels.labels, f.superpixels.n, "flowfit", rng=(0, 1, i))
        b, _ = motion_for_pair(p, cam, plane, f.superpixels.labels, f.superpixels.n, "flowfit", rng=(0, 1, i))
        assert a.valid == b.valid
        np.testing.assert_array_equal(a.agreement, b.agreement)
        np.testing.assert_array_equal(a.inconsistent, b.inconsistent)
