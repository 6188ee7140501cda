"""Ground-plane motion cue (Low & Manzanera 2010 §VI, after Braillon et al. 2006).

If every pixel of frame 0 showed the ground plane, frame 1 would be frame 0 moved by the ground's
expected image motion. So frame 1 is sampled at the position the ground hypothesis predicts for
every frame-0 pixel (``cv2.remap``) and compared with frame 0 patch by patch: where the two agree
the pixel is consistent with the ground, where a textured patch disagrees it is not on the ground
plane (it has height, hence parallax). The comparison is in frame-0 coordinates, so the cue belongs
to frame 0's superpixels ("the shifted and the next image").

Expected motion, two sources:

* ground robot / known motion: the ground homography from odometry and the camera mounting,
  ``H = K Rᵀ (I - c nᵀ / h) K⁻¹`` with ``R = R_c0_c1`` (camera 1 in camera 0), ``c`` camera 1's
  centre in camera-0 coordinates, ``n`` the plane's unit normal in camera 0 pointing away from the
  camera and ``h > 0`` its distance: a ground point ``X`` (``nᵀX = h``) seen in camera 1 is
  ``Rᵀ (X - c) = Rᵀ (I - c nᵀ / h) X``;
* downward MAV camera: the planar flow fit of :mod:`mav_ssl.flow.planar_fit` on derotated tracks
  (its RANSAC keeps the ground and rejects the obstacles), mapped back through the gyro rotation
  (``planar_fit_map``).

Frames whose measured motion is not the expected translation (a bump, a skid, a rotation the
odometry missed) are rejected first by a focus-of-expansion check (``foe_check``).

Similarity (eq. 10's s): mean-centred normalised correlation of the two 2r+1 patches times the
geometric mean of their standard deviations, ``s = ncc · sqrt(σ0 σ1) = cov / sqrt(σ0 σ1)``
(grey levels). Low-texture patches give s ≈ 0 whatever the match, so s > T needs both texture and
agreement. Per superpixel:

* ζ_i = fraction of its pixels with s > T (ground-consistent), the paper's eq. 10;
* o_i = fraction of its pixels that are textured (sqrt(σ0σ1) > σ_min) but have s ≤ T
  (inconsistent: obstacle evidence);
* the motion evidence ``z_i = ζ_i - o_i`` ∈ [-1, 1], 0 for untextured regions (no information).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraModel, Plane

__all__ = [
    "ground_homography",
    "relative_pose",
    "plane_in_camera",
    "homography_from_poses",
    "homography_map",
    "planar_fit_map",
    "rotation_map",
    "ventral_flow_check",
    "FOECheck",
    "foe_check",
    "track_corners",
    "patch_similarity",
    "MotionCue",
    "motion_cue",
]


# -- expected ground motion ----------------------------------------------------------------------
def ground_homography(K: np.ndarray, R_c0_c1: np.ndarray, c_c0_m: np.ndarray, n_c0: np.ndarray, h_m: float) -> np.ndarray:
    """(3, 3) homography taking frame-0 pixels of ground points to their frame-1 pixels.

    ``H = K R_c0_c1ᵀ (I - c nᵀ / h) K⁻¹`` (see the module notes); ``h_m > 0``.
    """
    if not (np.isfinite(h_m) and h_m > 0):
        raise ValueError(f"h_m (camera distance to the plane) must be > 0, got {h_m}")
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R_c0_c1, dtype=np.float64)
    c = np.asarray(c_c0_m, dtype=np.float64).reshape(3, 1)
    n = np.asarray(n_c0, dtype=np.float64).reshape(1, 3)
    return K @ R.T @ (np.eye(3) - c @ n / h_m) @ np.linalg.inv(K)


def relative_pose(R_ned_cam0, c_ned0_m, R_ned_cam1, c_ned1_m):
    """``(R_c0_c1, c_c0_m)``: camera 1's attitude and centre in camera-0 coordinates."""
    R0 = np.asarray(R_ned_cam0, dtype=np.float64)
    return R0.T @ np.asarray(R_ned_cam1, dtype=np.float64), R0.T @ (np.asarray(c_ned1_m, float) - np.asarray(c_ned0_m, float))


def plane_in_camera(plane: Plane, R_ned_cam, c_ned_m):
    """``(n_c, h_m)``: the plane's normal in camera coordinates, pointing away from the camera, and
    the camera's distance to it (``n_cᵀ X = h_m`` for plane points X in camera coordinates)."""
    n = plane.normal_ned
    h = float(plane.offset_m - n @ np.asarray(c_ned_m, float))  # n·(c + R X) = offset → (Rᵀn)·X = offset - n·c
    n_c = np.asarray(R_ned_cam, float).T @ n
    if h < 0:
        n_c, h = -n_c, -h
    return n_c, h


def homography_from_poses(camera: CameraModel, R_ned_cam0, c_ned0_m, R_ned_cam1, c_ned1_m, plane: Plane) -> np.ndarray:
    """Ground homography (frame 0 → frame 1 pixels) from two camera poses (e.g. odometry)."""
    R01, c01 = relative_pose(R_ned_cam0, c_ned0_m, R_ned_cam1, c_ned1_m)
    n_c, h = plane_in_camera(plane, R_ned_cam0, c_ned0_m)
    return ground_homography(camera.K, R01, c01, n_c, h)


def homography_map(H: np.ndarray, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y), each (H, W) float32: where ``H`` sends every pixel centre (for ``cv2.remap``).

    Pixels whose image under H is at or behind infinity (w <= 0) map to -1 (outside).
    """
    u, v = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
    Hm = np.asarray(H, dtype=np.float64)
    x = Hm[0, 0] * u + Hm[0, 1] * v + Hm[0, 2]
    y = Hm[1, 0] * u + Hm[1, 1] * v + Hm[1, 2]
    w = Hm[2, 0] * u + Hm[2, 1] * v + Hm[2, 2]
    ok = w > 1e-9
    ws = np.where(ok, w, 1.0)
    mx = np.where(ok, x / ws, -1.0).astype(np.float32)
    my = np.where(ok, y / ws, -1.0).astype(np.float32)
    return mx, my


def rotation_map(camera: CameraModel, R_c0_c1: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y) where frame-0 pixels would go under the rotation alone (points at infinity).

    With :func:`homography_map` / :func:`planar_fit_map` it gives the translational ground flow,
    ``hypot(map - rotation_map)``, the parallax sensitivity used by :func:`motion_cue`.
    """
    R = np.eye(3) if R_c0_c1 is None else np.asarray(R_c0_c1, dtype=np.float64)
    K = camera.K
    return homography_map(K @ R.T @ np.linalg.inv(K), camera.width_px, camera.height_px)


def planar_fit_map(fit, camera: CameraModel, R_c0_c1: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y) predicted frame-1 positions of every frame-0 pixel from a planar flow fit.

    ``fit`` is a :class:`mav_ssl.flow.planar_fit.FlowFit` on derotated tracks (frame 0 → frame 1):
    its model gives the translational flow ``(u, v)`` (normalised units per interval) at each pixel;
    the rotation is put back through the inverse rotation homography ``K R_c0_c1 K⁻¹``.
    """
    if not fit.valid:
        raise ValueError(f"planar_fit_map needs a valid FlowFit, got reason {fit.reason!r}")
    W, H = camera.width_px, camera.height_px
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x = (u - camera.cx) / camera.fx
    y = (v - camera.cy) / camera.fy
    one = np.ones_like(x)
    if fit.model == "linear":
        phu = phv = np.stack([one, x, y], -1)
    else:
        phu = np.stack([one, x, y, x * x, x * y], -1)
        phv = np.stack([one, x, y, y * y, x * y], -1)
    xd = x + phu @ fit.params_u  # derotated frame-1 position, normalised
    yd = y + phv @ fit.params_v
    pts = np.stack([xd, yd, one], -1)
    if R_c0_c1 is not None:
        # derotated p' = K R_c0_c1 K⁻¹ p1 ⇔ ray1 ∝ R_c0_c1ᵀ ray'
        pts = pts @ np.asarray(R_c0_c1, dtype=np.float64)  # row-vector form of R_c0_c1ᵀ · ray'
    w = pts[..., 2]
    ok = w > 1e-9
    ws = np.where(ok, w, 1.0)
    mx = np.where(ok, camera.fx * pts[..., 0] / ws + camera.cx, -1.0).astype(np.float32)
    my = np.where(ok, camera.fy * pts[..., 1] / ws + camera.cy, -1.0).astype(np.float32)
    return mx, my


def ventral_flow_check(fit, c_c0_m: np.ndarray, h_m: float, max_rel_error: float = 0.08) -> tuple[bool, str]:
    """Is a planar flow fit the *ground's* plane? Compare its ventral flow with telemetry's.

    A box top is a plane too, and when it fills much of the view RANSAC may prefer it; its flow
    is larger by h / (h - height). The telemetry (velocity × frame interval = camera displacement
    ``c_c0_m`` in camera-0 coordinates, and the rangefinder's ``h_m``) predicts the ground's ventral
    flow ``c_xy / h`` per interval; the fit's ``ventral_flow_1_s · dt_s`` must agree within
    ``max_rel_error`` of its length. Returns ``(ok, reason)``.
    """
    if not (np.isfinite(h_m) and h_m > 0):
        raise ValueError(f"h_m must be > 0, got {h_m}")
    expected = np.asarray(c_c0_m, dtype=np.float64)[:2] / h_m
    got = np.asarray(fit.ventral_flow_1_s, dtype=np.float64) * fit.dt_s
    scale = np.linalg.norm(expected)
    if not np.all(np.isfinite(got)):
        return False, "planar fit has no ventral flow"
    if scale < 1e-6:
        return False, "telemetry says the camera hardly moved sideways: ventral flow not checkable"
    err = float(np.linalg.norm(got - expected) / scale)
    if err > max_rel_error:
        return False, f"planar fit is not the ground: ventral flow off by {100 * err:.0f} % of telemetry's (> {100 * max_rel_error:.0f} %)"
    return True, ""


# -- focus of expansion ----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FOECheck:
    """Whether measured motion is the expected translation.

    Attributes
    ----------
    foe_cam : (3,) unit vector, the estimated direction of translation in camera-0 coordinates
        (the FOE as a ray; sign-free), NaN if not estimated.
    angle_deg : angle between it and the expected translation direction.
    residual_px : median length of the flow's component perpendicular to the radial direction from
        the FOE (px): what a rotation or a wrong FOE adds to a purely radial field.
    n_tracks : tracks used.
    valid : the frame passes; reason : why not.
    """

    foe_cam: np.ndarray
    angle_deg: float
    residual_px: float
    n_tracks: int
    valid: bool
    reason: str = ""


def track_corners(gray0: np.ndarray, gray1: np.ndarray, max_corners: int = 300, fb_max_px: float = 1.0,
                  quality: float = 1e-3, min_distance_px: float = 6.0):
    """Harris corners of frame 0 tracked into frame 1 by pyramidal Lucas–Kanade (the paper's FOE input).

    ``quality`` is relative to the strongest corner; 1e-3 rather than OpenCV's customary 1e-2 because
    one strong corner (a table leg against the wall) would otherwise leave the floor without any.
    Returns ``(points0_px, points1_px)``, (N, 2) float32, forward-backward checked.
    """
    p0 = cv2.goodFeaturesToTrack(gray0, max_corners, quality, min_distance_px, useHarrisDetector=True, k=0.04)
    if p0 is None or len(p0) == 0:
        e = np.zeros((0, 2), np.float32)
        return e, e.copy()
    lk = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, None, **lk)
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, p1, None, **lk)
    fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= fb_max_px)
    return p0.reshape(-1, 2)[ok], p1.reshape(-1, 2)[ok]


def foe_check(
    points0_px: np.ndarray,
    points1_px: np.ndarray,
    camera: CameraModel,
    t_expected_c0: np.ndarray,
    R_c0_c1: np.ndarray | None = None,
    max_angle_deg: float = 12.0,
    max_residual_px: float = 0.6,
    min_tracks: int = 12,
    min_flow_px: float = 0.5,
) -> FOECheck:
    """Estimate the focus of expansion of tracked flow and compare it with the expected translation.

    Under pure translation every flow line passes through the FOE ``e ∝ K t`` (whatever the
    depths), so the lines ``l_i = p0_i × p1_i`` (homogeneous, normalised coordinates, after
    removing the expected rotation ``R_c0_c1``) satisfy ``l_iᵀ e = 0``. ``e`` is the smallest right
    singular vector of the stacked unit-normal lines, refined by 3 rounds of reweighting
    (1 / max(|residual|, 1e-3)) against bad tracks. Homogeneous ``e`` also covers a FOE at infinity
    (a downward camera moving sideways). The frame passes when e is within ``max_angle_deg`` of
    ``t_expected_c0`` and the median flow component perpendicular to the directions radial from e
    is below ``max_residual_px`` — the paper's "mean and variance of the intersection points
    within thresholds", without its failure at a FOE near infinity.
    """
    p0 = np.asarray(points0_px, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(points1_px, dtype=np.float64).reshape(-1, 2)
    t = np.asarray(t_expected_c0, dtype=np.float64).reshape(3)
    nan3 = np.full(3, np.nan)
    if not np.linalg.norm(t) > 0:
        raise ValueError(f"t_expected_c0 must be a non-zero translation direction, got {t}")
    x0 = camera.pixel_to_normalized(p0) if len(p0) else p0
    x1 = camera.pixel_to_normalized(p1) if len(p1) else p1
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    if R_c0_c1 is not None and len(h1):
        h1 = h1 @ np.asarray(R_c0_c1, float).T  # ray in camera-0 orientation: R_c0_c1 · ray1
        h1 = h1 / h1[:, 2:3]
    flow_px = (h1[:, :2] - h0[:, :2]) * camera.fx
    mag = np.linalg.norm(flow_px, axis=1)
    keep = mag >= min_flow_px
    n = int(keep.sum())
    if n < min_tracks:
        return FOECheck(nan3, np.nan, np.nan, n, False, f"too few moving tracks ({n} < {min_tracks})")
    h0, h1, f = h0[keep], h1[keep], (h1 - h0)[keep, :2]
    L = np.cross(h0, h1)
    L /= np.linalg.norm(L[:, :2], axis=1, keepdims=True)
    w = np.ones(n)
    for _ in range(4):
        _, _, Vt = np.linalg.svd(L * w[:, None], full_matrices=False)
        e = Vt[-1]
        r = np.abs(L @ e)
        w = 1.0 / np.maximum(r, 1e-3)
    e = e / np.linalg.norm(e)
    # radial direction from the FOE at each point (homogeneous-safe: p·e_z - e_xy)
    radial = h0[:, :2] * e[2] - e[None, :2]
    cross = np.abs(f[:, 0] * radial[:, 1] - f[:, 1] * radial[:, 0])
    perp_px = camera.fx * cross / np.maximum(np.linalg.norm(radial, axis=1), 1e-12)
    residual = float(np.median(perp_px))
    te = t / np.linalg.norm(t)
    angle = float(np.degrees(np.arccos(np.clip(abs(e @ te), 0.0, 1.0))))
    if angle > max_angle_deg:
        return FOECheck(e, angle, residual, n, False, f"FOE {angle:.1f} deg from the expected translation (> {max_angle_deg})")
    if residual > max_residual_px:
        return FOECheck(e, angle, residual, n, False, f"flow not radial from the FOE: median {residual:.2f} px off (> {max_residual_px})")
    return FOECheck(e, angle, residual, n, True, "")


# -- similarity and per-superpixel confidence ------------------------------------------------------
def patch_similarity(gray0: np.ndarray, gray1_warped: np.ndarray, radius_px: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel patch similarity ``s = ncc · sqrt(σ0 σ1)`` and texture ``sqrt(σ0 σ1)`` (grey levels).

    Box windows of (2r+1)²; five box filters, no per-patch loop.
    """
    a = np.asarray(gray0, dtype=np.float32)
    b = np.asarray(gray1_warped, dtype=np.float32)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"need two equal 2-D images, got {a.shape} and {b.shape}")
    k = (2 * radius_px + 1, 2 * radius_px + 1)
    box = lambda z: cv2.boxFilter(z, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    ma, mb = box(a), box(b)
    va = np.maximum(box(a * a) - ma * ma, 0.0)
    vb = np.maximum(box(b * b) - mb * mb, 0.0)
    cov = box(a * b) - ma * mb
    tex = np.sqrt(np.sqrt(va * vb))
    s = cov / np.maximum(tex, 1e-3)
    return s, tex


@dataclass(frozen=True, eq=False)
class MotionCue:
    """Ground-plane motion cue of one frame pair, per superpixel of frame 0.

    Attributes
    ----------
    zeta : (n,) float64, ζ_i: fraction of the region's pixels with s > T.
    agreement : (n,) float64, ζ'_i: the same fraction with each pixel weighted by how telling its
        agreement is (see ``ground_flow_px`` of :func:`motion_cue`); = ζ without weights.
    inconsistent : (n,) float64, o_i: fraction textured (sqrt(σ0σ1) > σ_min) but with s <= T.
    evidence : (n,) float64, z_i = ζ'_i - o_i ∈ [-1, 1] (+ ground, - obstacle, 0 no information).
    similarity : (H, W) float32, s (NaN where the prediction leaves frame 1).
    valid : bool; reason : str.
    """

    zeta: np.ndarray
    agreement: np.ndarray
    inconsistent: np.ndarray
    evidence: np.ndarray
    similarity: np.ndarray
    valid: bool
    reason: str = ""

    @classmethod
    def invalid(cls, n: int, shape, reason: str) -> "MotionCue":
        z = np.zeros(n)
        return cls(z, z.copy(), z.copy(), z.copy(), np.full(shape, np.nan, np.float32), False, reason)


def motion_cue(
    gray0: np.ndarray,
    gray1: np.ndarray,
    map_x: np.ndarray,
    map_y: np.ndarray,
    labels: np.ndarray,
    n_regions: int,
    threshold: float = 8.0,
    sigma_min: float = 12.0,
    radius_px: int = 3,
    ground_flow_px: np.ndarray | None = None,
    flow_ref_px: float = 4.0,
) -> MotionCue:
    """ζ_i, o_i and z_i for frame 0's superpixels, given where the ground hypothesis puts each
    frame-0 pixel in frame 1 (``map_x``, ``map_y``; e.g. from :func:`homography_map`).

    Parameters
    ----------
    gray0, gray1 : (H, W) uint8 frames 0 and 1.
    map_x, map_y : (H, W) float32 predicted frame-1 pixel positions of frame-0 pixels.
    labels : (H, W) int superpixels of frame 0, 0 .. n_regions-1.
    threshold : T, similarity threshold (grey levels).
    sigma_min : texture (grey levels) above which a dissimilar patch counts as obstacle evidence;
        must be >= threshold, since a perfectly matching patch has s = its texture and would
        otherwise count as inconsistent (default 1.5 T: only where even ncc = 0.67 would pass).
    radius_px : patch half-size.
    ground_flow_px : optional (H, W) translational ground flow (px), e.g.
        ``hypot(map_x - rot_x, map_y - rot_y)`` with :func:`rotation_map`. Agreement only says
        "ground" where an obstacle would have moved differently: an object standing on the
        ground at relative depth δ in front of it moves by ≈ δ·f_g more, so agreement at small f_g
        (near the focus of expansion, far away) proves little. Ground-consistent pixels then count
        with weight ``min(1, f_g / flow_ref_px)`` in the evidence z (ζ itself stays the paper's
        unweighted fraction).
    flow_ref_px : the translational flow at which agreement counts fully.
    """
    if sigma_min < threshold:
        raise ValueError(f"sigma_min={sigma_min} must be >= threshold={threshold}")
    g0 = np.asarray(gray0)
    H, W = g0.shape
    warped = cv2.remap(np.asarray(gray1), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = (map_x >= radius_px) & (map_x <= W - 1 - radius_px) & (map_y >= radius_px) & (map_y <= H - 1 - radius_px)
    # a patch is only comparable if its whole window was predicted inside frame 1
    inside = cv2.erode(inside.astype(np.uint8), np.ones((2 * radius_px + 1,) * 2, np.uint8)).astype(bool)
    if not inside.any():
        return MotionCue.invalid(n_regions, (H, W), "the predicted motion leaves frame 1 everywhere")
    s, tex = patch_similarity(g0, warped, radius_px)
    lab = np.asarray(labels).ravel()
    ins = inside.ravel()
    sf, tf = s.ravel(), tex.ravel()
    good = ins & (sf > threshold)
    bad = ins & (sf <= threshold) & (tf > sigma_min)
    size = np.maximum(np.bincount(lab, minlength=n_regions), 1).astype(np.float64)
    zeta = np.bincount(lab, weights=good, minlength=n_regions) / size
    incons = np.bincount(lab, weights=bad, minlength=n_regions) / size
    if ground_flow_px is not None:
        if flow_ref_px <= 0:
            raise ValueError(f"flow_ref_px must be > 0, got {flow_ref_px}")
        wgt = np.minimum(np.nan_to_num(np.asarray(ground_flow_px, np.float64).ravel(), nan=0.0) / flow_ref_px, 1.0)
        zeta_w = np.bincount(lab, weights=good * wgt, minlength=n_regions) / size
    else:
        zeta_w = zeta
    sim = np.where(inside, s, np.nan).astype(np.float32)
    return MotionCue(zeta, zeta_w, incons, zeta_w - incons, sim, True, "")
