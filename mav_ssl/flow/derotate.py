"""Remove the camera's rotation between two frames from tracked flow (Ho et al. 2015, assumption c).

A static point seen by a camera that only rotates, ``R_c0_c1`` (camera at t1 in camera at t0),
moves in the ideal pinhole image as ``p0 ~ K R_c0_c1 K^-1 p1`` (homogeneous pixels), whatever its
depth. So mapping every ``p1`` through ``H = K R_c0_c1 K^-1`` gives what camera 1 would have seen
with camera 0's orientation: the remaining flow is due to translation alone, which is what the
planar flow model of :mod:`mav_ssl.flow.planar_fit` describes. This is exact for any rotation.

The camera is rigidly mounted: ``R_c0_c1 = R_body_cam.T @ R_b0_b1 @ R_body_cam``.

Distortion is removed first (``camera.undistort_points``): outputs are *ideal pinhole pixels* with
the same ``K``.

:func:`derotate_small_angle` is the shortcut the Paparazzi optical-flow module uses (subtract one
constant flow vector, ``pixels-per-radian × roll/pitch increment``, from every track, ignoring
yaw and the position-dependent terms). It is kept only as a baseline for ``mav-ssl eval``/bench to
compare against; the loop uses :func:`derotate`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel
from ..geometry import R_to_euler, so3_log
from .gyro import GyroBuffer, RotationEstimate, integrate_rates  # re-exported: the design places them here
from .track import FlowTracks

__all__ = [
    "DerotatedFlow",
    "rotation_homography",
    "rotation_prior_homography",
    "camera_rotation",
    "derotate",
    "derotate_small_angle",
    "GyroBuffer",
    "RotationEstimate",
    "integrate_rates",
]


@dataclass(frozen=True, eq=False)
class DerotatedFlow:
    """Tracks with the camera rotation removed, in ideal pinhole pixels.

    Attributes
    ----------
    points0_px : (N, 2) float64, undistorted positions in the previous frame.
    points1_px : (N, 2) float64, undistorted positions in the current frame mapped by the rotation
        homography into camera 0's orientation.
    flow_px : (N, 2) float64, ``points1_px - points0_px``: translational flow (px per interval).
    quality : (N,) float32, the tracker's forward-backward error (px), passed through.
    R_c0_c1 : (3, 3) float64, the camera rotation that was removed (camera(t0) <- camera(t1));
        NaN when invalid. ``rotation_rad`` is its rotation vector (rad, camera frame).
    t0_s, t1_s : frame times (s).
    valid : bool; reason : str, empty when valid.
    """

    points0_px: np.ndarray
    points1_px: np.ndarray
    flow_px: np.ndarray
    quality: np.ndarray
    R_c0_c1: np.ndarray
    t0_s: float
    t1_s: float
    valid: bool
    reason: str = ""

    @property
    def dt_s(self) -> float:
        return float(self.t1_s - self.t0_s)

    @property
    def n_tracks(self) -> int:
        return int(len(self.points0_px))

    @property
    def rotation_rad(self) -> np.ndarray:
        """(3,) rotation vector of ``R_c0_c1`` (camera frame, rad)."""
        return so3_log(self.R_c0_c1)

    @classmethod
    def invalid(cls, reason: str, tracks: FlowTracks | None = None) -> "DerotatedFlow":
        e2 = np.zeros((0, 2))
        t0 = tracks.t0_s if tracks is not None else float("nan")
        t1 = tracks.t1_s if tracks is not None else float("nan")
        return cls(e2, e2.copy(), e2.copy(), np.zeros(0, np.float32), np.full((3, 3), np.nan), t0, t1, False,
                   reason)


def rotation_homography(K: np.ndarray, R_c0_c1: np.ndarray) -> np.ndarray:
    """``H = K R_c0_c1 K^-1``: maps ideal pixels of camera 1 to where camera 0's orientation sees them.

    Parameters
    ----------
    K : (3, 3) camera matrix (px).
    R_c0_c1 : (3, 3) rotation camera(t0) <- camera(t1).

    Returns
    -------
    (3, 3) float64 homography on homogeneous pixels: ``p0 ~ H @ p1`` for a pure rotation.
    """
    K = np.asarray(K, dtype=np.float64)
    return K @ np.asarray(R_c0_c1, dtype=np.float64) @ np.linalg.inv(K)


def rotation_prior_homography(R_b0_b1, camera: CameraModel) -> np.ndarray:
    """Where the rotation alone moves pixels from frame 0 to frame 1: ``K R_c0_c1ᵀ K^-1``.

    The inverse of :func:`rotation_homography`, for :meth:`CornerTracker.update`'s
    ``prior_homography`` (LK's starting point). It ignores distortion, which is fine for a prior.
    ``R_b0_b1`` may be a :class:`RotationEstimate`; an invalid one gives None (no prior).
    """
    if isinstance(R_b0_b1, RotationEstimate):
        if not R_b0_b1.valid:
            return None
        R_b0_b1 = R_b0_b1.R_b0_b1
    return rotation_homography(camera.K, camera_rotation(R_b0_b1, camera.R_body_cam).T)


def camera_rotation(R_b0_b1: np.ndarray, R_body_cam: np.ndarray) -> np.ndarray:
    """``R_c0_c1 = R_body_cam.T @ R_b0_b1 @ R_body_cam`` for a rigidly mounted camera."""
    R_body_cam = np.asarray(R_body_cam, dtype=np.float64)
    return R_body_cam.T @ np.asarray(R_b0_b1, dtype=np.float64) @ R_body_cam


def _check_rotation(tracks: FlowTracks, R_b0_b1) -> tuple[np.ndarray | None, str]:
    if isinstance(R_b0_b1, RotationEstimate):
        if not R_b0_b1.valid:
            return None, f"gyro: {R_b0_b1.reason}"
        R_b0_b1 = R_b0_b1.R_b0_b1
    R = np.asarray(R_b0_b1, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_b0_b1 must be a (3, 3) rotation matrix or a RotationEstimate, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        return None, "gyro: non-finite rotation"
    if not tracks.valid:
        return None, tracks.reason
    return R, ""


def derotate(tracks: FlowTracks, R_b0_b1, camera: CameraModel) -> DerotatedFlow:
    """Undistort the tracks and remove the rotation ``R_b0_b1`` exactly (rotation homography).

    Parameters
    ----------
    tracks : the tracker's output for frames t0 → t1.
    R_b0_b1 : (3, 3) body rotation between the two capture times (``v_b0 = R_b0_b1 @ v_b1``), or
        the :class:`~mav_ssl.flow.gyro.RotationEstimate` that holds it.
    camera : intrinsics, distortion and mounting.

    Returns
    -------
    DerotatedFlow; invalid (with the reason) when the tracks or the rotation are.
    """
    R, reason = _check_rotation(tracks, R_b0_b1)
    if R is None:
        return DerotatedFlow.invalid(reason, tracks)
    R_c0_c1 = camera_rotation(R, camera.R_body_cam)
    # H = K R K^-1 applied in two steps (normalise, rotate the ray, re-project): the same map as
    # rotation_homography(), without inverting K and with distortion removed on the way in.
    n = tracks.n_tracks
    xy = camera.pixel_to_normalized(np.concatenate([tracks.points0_px, tracks.points1_px]))  # one call
    xy0, xy1 = xy[:n], xy[n:]
    ray = xy1 @ R_c0_c1[:, :2].T + R_c0_c1[:, 2]  # (N, 3): R_c0_c1 @ (x1, y1, 1)
    z = ray[:, 2]
    if np.any(z <= 1e-9):
        return DerotatedFlow.invalid(
            f"rotation of {np.degrees(np.linalg.norm(so3_log(R_c0_c1))):.0f} deg maps tracks behind the camera",
            tracks)
    f = np.array([camera.fx, camera.fy])
    c = camera.K[:2, 2]
    p0 = xy0 * f + c
    p1r = (ray[:, :2] / z[:, None]) * f + c
    return DerotatedFlow(p0, p1r, p1r - p0, tracks.quality, R_c0_c1, tracks.t0_s, tracks.t1_s, True, "")


def derotate_small_angle(tracks: FlowTracks, R_b0_b1, camera: CameraModel) -> DerotatedFlow:
    """BASELINE ONLY (not used in the loop): Paparazzi's small-angle derotation.

    Subtracts the same flow vector from every track: the body roll/pitch increments (Euler angles
    of ``R_b0_b1``, i.e. the attitude-difference shortcut), rotated into the camera frame, times
    Paparazzi's pixels-per-radian ``width_px / HFOV`` and ``height_px / VFOV``. It ignores rotation
    about the optical axis (yaw for a downward camera), the position-dependent rotational flow and
    the non-linearity of large angles, so it leaves residual flow that :func:`derotate` does not.
    Points are undistorted as in :func:`derotate`, so only the rotation model differs.
    """
    R, reason = _check_rotation(tracks, R_b0_b1)
    if R is None:
        return DerotatedFlow.invalid(reason, tracks)
    roll, pitch, _yaw = R_to_euler(R)
    theta_c = camera.R_body_cam.T @ np.array([float(roll), float(pitch), 0.0])
    hfov = 2.0 * np.arctan(camera.width_px / (2.0 * camera.fx))
    vfov = 2.0 * np.arctan(camera.height_px / (2.0 * camera.fy))
    # To first order a camera rotation theta moves the image centre by (-fx*theta_y, +fy*theta_x).
    rot_flow = np.array([-(camera.width_px / hfov) * theta_c[1], (camera.height_px / vfov) * theta_c[0]])
    p0 = camera.undistort_points(tracks.points0_px)
    p1 = camera.undistort_points(tracks.points1_px) - rot_flow
    return DerotatedFlow(p0, p1, p1 - p0, tracks.quality, camera_rotation(R, camera.R_body_cam),
                         tracks.t0_s, tracks.t1_s, True, "")
