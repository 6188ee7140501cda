"""Corner tracker on real textures warped by known motions; corner budget and spread; bad frames."""
from pathlib import Path

import cv2
import numpy as np
import pytest

import mav_ssl
from mav_ssl.flow import CornerTracker, FlowTracks, bucket_corners, fast_scores

TEXTURES = Path(mav_ssl.__file__).parent / "sim" / "data" / "textures"
OFF = np.array([96.0, 136.0])  # crop origin (x, y) of the 320x240 frame inside the 512x512 texture


def _texture(name):
    img = cv2.imread(str(TEXTURES / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (512, 512)
    return img


def _crop(img):
    x, y = OFF.astype(int)
    return np.ascontiguousarray(img[y : y + 240, x : x + 320])


def _warped(img, M):
    """Frame of the texture after the affine motion M (2x3, texture pixels): p -> M [p; 1]."""
    return _crop(cv2.warpAffine(img, M, (512, 512), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT))


def _true_flow(M, p0):
    p = p0 + OFF
    return p @ M[:, :2].T + M[:, 2] - p


def _noisy(frame, rng, std=1.0):
    return np.clip(frame + rng.normal(0, std, frame.shape), 0, 255).astype(np.uint8)


MOTIONS = {
    "subpixel": np.array([[1.0, 0.0, 0.37], [0.0, 1.0, -0.81]]),
    "large": np.array([[1.0, 0.0, -6.4], [0.0, 1.0, 4.2]]),
    # a small rotation + scale (divergence) about the frame centre + translation
    "affine": None,
}


def _affine():
    c = OFF + [159.5, 119.5]
    A = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), 1.5, 1.02)
    A[:, 2] += [0.6, 0.25]
    return A


M0 = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5]])  # half-pixel shift: both frames are interpolated


def _compose(M, N):
    return (np.vstack([M, [0, 0, 1]]) @ np.vstack([N, [0, 0, 1]]))[:2]


@pytest.mark.parametrize("texture", ["grass.png", "gravel.png"])
@pytest.mark.parametrize("motion", list(MOTIONS))
def test_flow_of_a_known_warp_is_recovered(texture, motion):
    # Both frames go through the same cubic interpolation (frame 0 shifted by half a pixel, frame 1
    # by the motion after that), so the truth is exactly M p - p for frame-0 texture point p.
    img = _texture(texture)
    M = MOTIONS[motion] if MOTIONS[motion] is not None else _affine()
    tr = CornerTracker()
    first = tr.update(_warped(img, M0), 10.0)
    assert not first.valid and first.reason == "first frame"
    res = tr.update(_warped(img, _compose(M, M0)), 10.0 + 1 / 30)
    assert res.valid and res.reason == ""
    assert res.n_tracks >= 100 and res.n_detected <= tr.max_corners
    assert res.t0_s == 10.0 and res.t1_s == 10.0 + 1 / 30
    d = res.flow_px - _true_flow(M, res.points0_px.astype(np.float64))
    err = np.linalg.norm(d, axis=1)
    assert np.median(err) < 0.05
    assert np.percentile(err, 95) < 0.12
    assert np.all(np.abs(d.mean(axis=0)) < 0.02)  # no bias
    np.testing.assert_allclose(res.flow_px, res.points1_px - res.points0_px, atol=1e-6)
    assert res.quality.dtype == np.float32 and np.all(res.quality <= tr.fb_max_px)


def test_prior_homography_recovers_motion_beyond_the_pyramid_reach():
    # 26 px is beyond what a 1-level pyramid with a 9x9 window captures; a prior (as the gyro
    # gives for rotation) 2 px off the truth is enough for LK to lock on.
    img = _texture("gravel.png")
    M = np.array([[1.0, 0.0, 26.3], [0.0, 1.0, -17.6]])
    f0, f1 = _warped(img, M0), _warped(img, _compose(M, M0))
    blind = CornerTracker(max_level=1)
    blind.update(f0, 0.0)
    res = blind.update(f1, 0.04)
    ok = np.linalg.norm(res.flow_px - [26.3, -17.6], axis=1) < 0.3
    assert ok.sum() < 0.5 * res.n_detected
    aided = CornerTracker(max_level=1)
    aided.update(f0, 0.0)
    prior = np.array([[1.0, 0.0, 24.5], [0.0, 1.0, -16.0], [0.0, 0.0, 1.0]])
    res = aided.update(f1, 0.04, prior_homography=prior)
    assert res.valid and res.n_tracks >= 0.8 * res.n_detected  # the rest leave the image
    err = np.linalg.norm(res.flow_px - [26.3, -17.6], axis=1)
    assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.12


def test_unusable_prior_is_ignored_and_a_misshapen_one_raises():
    frames = _good_frames(3)
    tr = CornerTracker()
    tr.update(frames[0], 0.0)
    assert tr.update(frames[1], 0.04, prior_homography=np.full((3, 3), np.nan)).valid
    assert tr.update(frames[2], 0.08, prior_homography=np.zeros((3, 3))).valid
    with pytest.raises(ValueError, match="prior_homography"):
        tr.update(frames[2], 0.12, prior_homography=np.eye(2))


def test_corners_spread_over_every_grid_cell_within_the_budget():
    for name in ("grass.png", "gravel.png"):
        tr = CornerTracker(max_corners=120, grid=(4, 4))
        frame = _crop(_texture(name))
        tr.update(frame, 0.0)
        res = tr.update(_warped(_texture(name), np.array([[1.0, 0, 0.5], [0, 1.0, 0.5]])), 0.05)
        assert res.valid and res.n_detected == 120
        cells = (res.points0_px[:, 0] * 4 // 320).astype(int) + 4 * (res.points0_px[:, 1] * 4 // 240).astype(int)
        counts = np.bincount(cells, minlength=16)
        assert np.all(counts > 0), counts
        assert counts.max() <= 2 * 120 / 16  # no cell takes the budget


def test_adaptive_threshold_converges_toward_the_budget():
    rng = np.random.default_rng(0)
    img = _texture("gravel.png")
    tr = CornerTracker(max_corners=100, fast_threshold=5.0, detect_ratio=2.0)
    counts = []
    for i in range(25):
        M = np.array([[1.0, 0, 0.4 * i], [0, 1.0, 0.2 * i]])
        tr.update(_noisy(_warped(img, M), rng), i / 30)
        counts.append(tr.n_raw_)
    assert counts[0] > 4 * 200  # threshold 5 finds far too many
    assert all(0.5 * 200 <= c <= 2.0 * 200 for c in counts[-5:]), counts
    assert tr.threshold_ > 5.0


def test_fast_scores_equal_opencv_keypoint_responses():
    gray = _crop(_texture("grass.png"))
    kps = cv2.FastFeatureDetector_create(25, True).detect(gray)
    pts = cv2.KeyPoint_convert(kps)
    inside = (pts[:, 0] >= 3) & (pts[:, 0] < 317) & (pts[:, 1] >= 3) & (pts[:, 1] < 237)
    resp = np.array([k.response for k in kps])[inside]  # the Python loop fast_scores avoids
    assert inside.sum() > 500
    np.testing.assert_array_equal(fast_scores(gray, pts[inside]), resp)


def _bucket_reference(points, scores, size, grid, budget):
    """Plain-Python round-robin bucketing: rank r of every cell before rank r + 1 of any."""
    w, h = size
    cells = {}
    for i, (p, s) in enumerate(zip(points, scores)):
        c = (min(int(p[1] * grid[1] / h), grid[1] - 1), min(int(p[0] * grid[0] / w), grid[0] - 1))
        cells.setdefault(c, []).append((-s, i))
    ranked = []
    for members in cells.values():
        for r, (neg, i) in enumerate(sorted(members)):
            ranked.append((r, neg, i))
    return [i for _, _, i in sorted(ranked)[:budget]]


def test_bucketing_matches_a_plain_reference():
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(0, [320, 240], (300, 2)), rng.uniform([0, 0], [80, 60], (200, 2))])
    scores = rng.permutation(len(pts)).astype(float)  # distinct, so the order is unique
    for budget in (10, 50, 150, 600):
        got = bucket_corners(pts, scores, (320, 240), (4, 3), budget)
        assert list(got) == _bucket_reference(pts, scores, (320, 240), (4, 3), budget)
    assert len(bucket_corners(pts[:0], scores[:0], (320, 240), (4, 3), 10)) == 0


def test_forward_backward_check_drops_occluded_tracks():
    img = _texture("grass.png")
    rng = np.random.default_rng(2)
    M = np.array([[1.0, 0, 0.8], [0, 1.0, 0.3]])
    f1 = _warped(img, M)
    f1[60:160, 100:220] = rng.integers(0, 256, (100, 120), dtype=np.uint8)  # something else appears
    bad = {}
    for fb in (0.5, 1e3):  # with the check, and without it in effect
        tr = CornerTracker(fb_max_px=fb)
        tr.update(_crop(img), 0.0)
        res = tr.update(f1, 0.04)
        assert res.valid
        inside = ((res.points0_px[:, 0] > 106) & (res.points0_px[:, 0] < 214)
                  & (res.points0_px[:, 1] > 66) & (res.points0_px[:, 1] < 154))
        err = np.linalg.norm(res.flow_px - _true_flow(M, res.points0_px.astype(np.float64)), axis=1)
        bad[fb] = (int(inside.sum()), int(np.sum(err > 1.0)))
    assert bad[1e3][0] >= 10 and bad[1e3][1] >= 10  # occluded corners do get "tracked" without it
    # With it, none whose window lies inside the occluder; a few half-occluded ones at its edge.
    assert bad[0.5][0] <= 1 and bad[0.5][1] <= 4


def _good_frames(n, start=0):
    img = _texture("gravel.png")
    rng = np.random.default_rng(3 + start)
    return [_noisy(_warped(img, np.array([[1.0, 0, 0.5 * (i + start)], [0, 1.0, 0.3 * (i + start)]])), rng)
            for i in range(n)]


def _ramp():
    return np.tile(np.linspace(40, 200, 320).astype(np.uint8), (240, 1))


BAD_FRAMES = {
    "black frame": lambda g: np.full((240, 320), 3, np.uint8),
    "saturated frame": lambda g: np.where(np.arange(320)[None, :] < 250, 255, g).astype(np.uint8),
    "textureless frame": lambda g: np.full((240, 320), 128, np.uint8),
    "textureless frame: 0 FAST": lambda g: _ramp(),  # contrast but no corners
    "frozen frame": lambda g: g.copy(),
    "not an image": lambda g: g.astype(np.float32),
    "not an image: expected HxW": lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGR),
}


@pytest.mark.parametrize("kind", list(BAD_FRAMES))
def test_bad_frame_gives_invalid_with_reason_and_the_tracker_recovers(kind):
    frames = _good_frames(4)
    tr = CornerTracker()
    assert tr.update(frames[0], 0.0).reason == "first frame"
    assert tr.update(frames[1], 0.04).valid
    bad = BAD_FRAMES[kind](frames[1])
    res = tr.update(bad, 0.08)
    assert not res.valid and res.reason.startswith(kind), res.reason
    assert res.n_tracks == 0
    res = tr.update(frames[2], 0.12)
    assert not res.valid and res.reason == "re-seeded after a bad frame"
    res = tr.update(frames[3], 0.16)
    assert res.valid and res.t0_s == 0.12 and res.n_tracks >= 100


def test_bad_times_and_non_arrays_never_raise():
    frames = _good_frames(5)
    tr = CornerTracker()
    tr.update(frames[0], 1.0)
    assert tr.update(frames[1], 1.0).reason.startswith("bad time")  # not after the previous
    tr.update(frames[1], 1.1)
    assert tr.update(frames[2], float("nan")).reason.startswith("bad time")
    assert tr.update(None, 1.3).reason.startswith("not an image")
    assert tr.update(frames[2][:10, :10], 1.3).reason.startswith("not an image")
    assert tr.update(frames[3], "soon").reason.startswith("bad time")
    tr.update(frames[3], 1.4)
    assert tr.update(frames[4], 1.5).valid


def test_repeated_frozen_buffer_stays_frozen_and_reset_forgets():
    frames = _good_frames(3)
    tr = CornerTracker()
    tr.update(frames[0], 0.0)
    assert tr.update(frames[0].copy(), 0.04).reason.startswith("frozen")
    assert tr.update(frames[0].copy(), 0.08).reason.startswith("frozen")
    assert tr.update(frames[1], 0.12).reason == "re-seeded after a bad frame"
    tr.reset()
    assert tr.update(frames[2], 0.16).reason == "first frame"


def test_size_change_reseeds_without_error():
    tr = CornerTracker()
    big = _good_frames(1)[0]
    tr.update(big, 0.0)
    res = tr.update(np.ascontiguousarray(big[:200, :280]), 0.04)
    assert not res.valid and res.reason == "first frame"


@pytest.mark.parametrize(
    "kwargs",
    [{"max_corners": 0}, {"max_corners": 2.5}, {"grid": (0, 4)}, {"win_size": (8, 8)},
     {"fast_threshold": 2.0, "min_threshold": 5.0}, {"fb_max_px": 0.0}, {"max_level": -1}],
)
def test_configuration_errors_raise(kwargs):
    with pytest.raises(ValueError):
        CornerTracker(**kwargs)


def test_invalid_tracks_have_consistent_empty_arrays():
    t = FlowTracks.invalid("first frame", np.nan, 1.0)
    assert t.points0_px.shape == (0, 2) and t.quality.shape == (0,) and t.n_tracks == 0


def _bilinear(img, uv):
    """Bilinear sample of an (H, W, C) float map at (N, 2) pixel positions."""
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    fx = (uv[:, 0] - x0)[:, None]
    fy = (uv[:, 1] - y0)[:, None]
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def test_rendered_lateral_flight_over_flat_ground_end_to_end():
    # Track rendered frames of a multicopter-like flight (rotations, gyro off the frame clock),
    # derotate with the flight's gyro and fit: the tracked flow matches the renderer's ground
    # truth (its hit points re-projected into the next camera), and the fit the true motion.
    from mav_ssl.camera import CameraModel, camera_pose
    from mav_ssl.flow import derotate, fit_planar_flow, integrate_rates, rotation_prior_homography
    from mav_ssl.sim.flight import make_flight
    from mav_ssl.sim.render import Renderer
    from mav_ssl.sim.scenario import load_scenario

    cam = CameraModel.default()
    scenario = load_scenario("flat_grass")
    plane = scenario.ground_plane
    renderer = Renderer(scenario, cam, rng=0)
    flight = make_flight("lateral", height_m=3.0, speed_m_s=1.5, heading_deg=30.0, duration_s=0.3, fps=30.0,
                         scenario_plane=plane, rng=1)
    tracker = CornerTracker()
    prev = None
    n_checked = 0
    for i, t in enumerate(flight.t_s):
        R, c = camera_pose(flight.p_ned[i], flight.R_ned_body[i], cam)
        frame = renderer.render(R, c)
        # As the loop does: the gyro's rotation since the previous frame is LK's starting point.
        prior = None if i == 0 else rotation_prior_homography(
            integrate_rates(flight.imu_t_s, flight.gyro_rad_s, float(flight.t_s[i - 1]), float(t)), cam)
        tracks = tracker.update(frame.gray, float(t), prior_homography=prior)
        if prev is None:
            assert tracks.reason == "first frame"
            prev = (R, c, frame)
            continue
        R0, c0, frame0 = prev
        prev = (R, c, frame)
        assert tracks.valid and tracks.n_tracks >= 100
        P = _bilinear(frame0.points_ned.astype(np.float64), tracks.points0_px.astype(np.float64))
        uv1, in_front = cam.project_ned(P, R, c)
        err = np.linalg.norm(tracks.points1_px - uv1, axis=1)
        assert np.median(err) < 0.08 and np.percentile(err, 95) < 0.2

        fit = fit_planar_flow(*_derotated(tracks, flight, cam, derotate, integrate_rates), cam, tracks.dt_s, rng=0)
        assert fit.valid and fit.roughness_px < 0.1 and fit.n_inliers >= 0.95 * fit.n_corners
        # Truth in camera 0's frame: velocity over the interval, distance to the plane along the axis.
        v_cam = R0.T @ ((c - c0) / tracks.dt_s)
        hit, _ = cam.ground_intersection(np.array([[cam.cx, cam.cy]]), R0, c0, plane)
        h_axis = float((R0.T @ (hit[0] - c0))[2])
        np.testing.assert_allclose(fit.ventral_flow_1_s, v_cam[:2] / h_axis, atol=0.01 * np.linalg.norm(v_cam) / h_axis)
        assert abs(fit.divergence_1_s - 2 * v_cam[2] / h_axis) < 0.02
        n = R0.T @ plane.normal_ned
        true_slope = np.arctan([-n[0] / n[2], -n[1] / n[2]])  # Z = h + aX + bY in camera 0
        assert fit.slope_observable
        assert np.all(np.abs(fit.slope_rad - true_slope) < np.radians(1.5))
        n_checked += 1
    assert n_checked == len(flight.t_s) - 1


def _derotated(tracks, flight, cam, derotate, integrate_rates):
    rot = integrate_rates(flight.imu_t_s, flight.gyro_rad_s, tracks.t0_s, tracks.t1_s)
    assert rot.valid
    d = derotate(tracks, rot, cam)
    assert d.valid
    return d.points0_px, d.flow_px
