"""Camera model and rotation helpers against closed forms."""
import numpy as np
import pytest

from mav_ssl.camera import CameraModel, Plane, camera_pose
from mav_ssl.geometry import R_BODY_CAM_DOWN, R_to_euler, euler_to_R, so3_exp, so3_log


def test_default_camera_has_50_deg_hfov_and_looks_down_with_top_to_nose():
    cam = CameraModel.default()
    assert cam.size == (320, 240)
    hfov = 2 * np.degrees(np.arctan((cam.width_px / 2) / cam.fx))
    assert hfov == pytest.approx(50.0)
    # optical axis along body down; image "up" (-y_cam) is the nose (+x_body); x_cam is body right
    np.testing.assert_allclose(cam.R_body_cam @ [0, 0, 1], [0, 0, 1])
    np.testing.assert_allclose(cam.R_body_cam @ [0, -1, 0], [1, 0, 0])
    np.testing.assert_allclose(cam.R_body_cam @ [1, 0, 0], [0, 1, 0])


def test_rotation_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = rng.normal(size=3)
        w *= rng.uniform(0, 3.1) / np.linalg.norm(w)  # log is the inverse below π
        np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-9)
        roll, pitch, yaw = rng.uniform(-1.4, 1.4, 3)
        r2, p2, y2 = R_to_euler(euler_to_R(roll, pitch, yaw))
        np.testing.assert_allclose([r2, p2, y2], [roll, pitch, yaw], atol=1e-12)
    # a positive yaw turns the nose (x) toward east (y)
    np.testing.assert_allclose(euler_to_R(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # a positive pitch raises the nose: body x gets a negative (up) down-component
    assert (euler_to_R(0, 0.2, 0) @ [1, 0, 0])[2] < 0
    # exp of a small rotation agrees with I + [w]x to second order
    w = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(so3_exp(w), np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]), atol=1e-17)


def test_pixel_normalized_round_trip_with_distortion():
    cam = CameraModel.from_fov(dist=[-0.25, 0.08, 0.001, -0.0005, 0.0])
    rng = np.random.default_rng(1)
    uv = rng.uniform([5, 5], [315, 235], size=(200, 2))
    xy = cam.pixel_to_normalized(uv)
    np.testing.assert_allclose(cam.normalized_to_pixel(xy), uv, atol=1e-3)
    # ideal-pinhole pixels of the undistorted points are where K alone puts them
    np.testing.assert_allclose(cam.undistort_points(uv), xy * [cam.fx, cam.fy] + [cam.cx, cam.cy])


def test_nadir_ground_intersection_closed_form():
    cam = CameraModel.default()
    h = 7.0
    R_ned_cam, c = camera_pose(np.array([10.0, -3.0, -h]), np.eye(3), cam)
    uv = np.array([[cam.cx, cam.cy], [cam.cx + 100, cam.cy], [cam.cx, cam.cy - 50]])
    pts, rng_m = cam.ground_intersection(uv, R_ned_cam, c)
    np.testing.assert_allclose(pts[0], [10.0, -3.0, 0.0], atol=1e-12)
    # image right = east, image up = north, at ground distance h·du/f
    np.testing.assert_allclose(pts[1], [10.0, -3.0 + h * 100 / cam.fx, 0.0], atol=1e-12)
    np.testing.assert_allclose(pts[2], [10.0 + h * 50 / cam.fy, -3.0, 0.0], atol=1e-12)
    assert rng_m[0] == pytest.approx(h)
    # and projecting the ground points back returns the pixels
    back, in_front = cam.project_ned(pts, R_ned_cam, c)
    assert in_front.all()
    np.testing.assert_allclose(back, uv, atol=1e-9)


def test_ground_intersection_tilted_and_sloped():
    cam = CameraModel.default()
    rng = np.random.default_rng(2)
    plane = Plane.sloped(0.2, -0.1, altitude_m=1.0)
    for _ in range(20):
        R_ned_body = euler_to_R(*rng.uniform(-0.3, 0.3, 3))
        R_ned_cam, c = camera_pose(np.array([*rng.uniform(-5, 5, 2), -8.0]), R_ned_body, cam)
        uv = rng.uniform([0, 0], [319, 239], size=(50, 2))
        pts, _ = cam.ground_intersection(uv, R_ned_cam, c, plane)
        # on the plane, and seen at the same pixels
        np.testing.assert_allclose(pts @ plane.normal_ned, plane.offset_m, atol=1e-9)
        np.testing.assert_allclose(-pts[:, 2], plane.altitude_at(pts[:, 0], pts[:, 1]), atol=1e-9)
        back, _ = cam.project_ned(pts, R_ned_cam, c)
        np.testing.assert_allclose(back, uv, atol=1e-7)


def test_ray_pointing_away_from_ground_misses():
    cam = CameraModel.default()
    # camera looking up (vehicle upside down)
    R_ned_cam, c = camera_pose(np.array([0.0, 0.0, -5.0]), euler_to_R(np.pi, 0, 0), cam)
    pts, r = cam.ground_intersection(np.array([[cam.cx, cam.cy]]), R_ned_cam, c)
    assert np.isnan(pts).all() and np.isnan(r).all()


def test_ground_point_below_matches_attitude():
    cam = CameraModel.default()
    # rolled right by 10°, the belly faces west: the optical axis meets the ground h·tan(10°) west
    pts = cam.ground_point_below(np.array([[cam.cx, cam.cy]]), euler_to_R(np.radians(10), 0, 0), 5.0)
    np.testing.assert_allclose(pts[0], [0.0, -5.0 * np.tan(np.radians(10)), 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="height_m"):
        cam.ground_point_below(np.zeros((1, 2)), np.eye(3), -1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K=np.eye(2)), "K must be"),
        (dict(K=np.diag([-1.0, 1.0, 1.0])), "K must be"),
        (dict(K=np.eye(3), dist=[0.1, 0.2, 0.3]), "dist must"),
        (dict(K=np.eye(3), R_body_cam=np.diag([1.0, 1.0, -1.0])), "R_body_cam"),
        (dict(K=np.eye(3), width_px=0), "image size"),
    ],
)
def test_bad_camera_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CameraModel(**kwargs)


def test_plane_rejects_zero_normal():
    with pytest.raises(ValueError, match="plane normal"):
        Plane(np.zeros(3))
    assert Plane.flat(2.0).altitude_at(3.0, 4.0) == pytest.approx(2.0)
    assert R_BODY_CAM_DOWN.shape == (3, 3)
