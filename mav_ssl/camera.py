"""Pinhole camera with OpenCV distortion, mounted on the vehicle.

Frames: camera is OpenCV's (x right, y down, z optical axis); body is FRD; world is local NED.
``R_body_cam`` is the mounting rotation; ``t_body_cam_m`` the camera's position in the body frame.
Pixel coordinates ``uv_px`` are (column, row) as OpenCV uses them, pixel centres at integers.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .geometry import R_BODY_CAM_DOWN

__all__ = ["CameraModel", "Plane", "camera_pose"]


@dataclass(frozen=True, eq=False)
class Plane:
    """The plane ``normal_ned · X = offset_m`` in local NED; ``normal_ned`` is unit length.

    Flat ground at zero altitude is ``Plane.flat()``: normal up (0, 0, -1), offset 0.
    """

    normal_ned: np.ndarray
    offset_m: float = 0.0

    def __post_init__(self):
        n = np.asarray(self.normal_ned, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(n)
        if not np.isfinite(norm) or norm == 0:
            raise ValueError(f"plane normal must be a finite non-zero 3-vector, got {self.normal_ned!r}")
        object.__setattr__(self, "normal_ned", n / norm)
        object.__setattr__(self, "offset_m", float(self.offset_m) / norm)

    @classmethod
    def flat(cls, altitude_m: float = 0.0) -> "Plane":
        """Horizontal ground at ``altitude_m`` above the NED origin (D = -altitude_m)."""
        return cls(np.array([0.0, 0.0, -1.0]), altitude_m)

    @classmethod
    def sloped(cls, slope_north: float, slope_east: float, altitude_m: float = 0.0) -> "Plane":
        """Ground whose altitude rises by ``slope_north`` m per m north and ``slope_east`` per m east."""
        # altitude = -D = a + sN·N + sE·E  <=>  (-sN, -sE, -1)·X = a
        return cls(np.array([-slope_north, -slope_east, -1.0]), altitude_m)

    def altitude_at(self, north_m, east_m) -> np.ndarray:
        """Ground altitude (m, up) under the given north/east coordinates."""
        n = self.normal_ned
        return (n[0] * np.asarray(north_m) + n[1] * np.asarray(east_m) - self.offset_m) / n[2]


def camera_pose(p_ned_m: np.ndarray, R_ned_body: np.ndarray, camera: "CameraModel"):
    """World pose of the camera: ``(R_ned_cam, c_ned_m)`` from the vehicle's position and attitude."""
    R_ned_body = np.asarray(R_ned_body, dtype=np.float64)
    R_ned_cam = R_ned_body @ camera.R_body_cam
    c_ned = np.asarray(p_ned_m, dtype=np.float64) + R_ned_body @ camera.t_body_cam_m
    return R_ned_cam, c_ned


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics (OpenCV ``K`` and ``dist``), image size and mounting of one camera.

    Parameters
    ----------
    K : (3, 3) float64 camera matrix, pixels.
    dist : (5,) float64 OpenCV distortion (k1, k2, p1, p2, k3); zeros for an ideal pinhole.
    width_px, height_px : image size.
    R_body_cam : (3, 3) rotation body←camera. The default looks down with the image top to the nose.
    t_body_cam_m : (3,) camera position in the body frame (FRD, m).
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width_px: int = 320
    height_px: int = 240
    R_body_cam: np.ndarray = field(default_factory=lambda: R_BODY_CAM_DOWN.copy())
    t_body_cam_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be a finite 3x3 camera matrix with fx, fy > 0, got {self.K!r}")
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (4, 5, 8, 12, 14):
            raise ValueError(f"dist must have 4, 5, 8, 12 or 14 OpenCV coefficients, got {dist.size}")
        R = np.asarray(self.R_body_cam, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"R_body_cam must be a proper rotation matrix, got {self.R_body_cam!r}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R_body_cam", R)
        object.__setattr__(self, "t_body_cam_m", np.asarray(self.t_body_cam_m, dtype=np.float64).reshape(3))

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_fov(
        cls,
        width_px: int = 320,
        height_px: int = 240,
        hfov_deg: float = 50.0,
        dist=None,
        R_body_cam=None,
        t_body_cam_m=None,
    ) -> "CameraModel":
        """Square-pixel camera with principal point at the image centre and horizontal FOV ``hfov_deg``."""
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"hfov_deg must be in (1, 179), got {hfov_deg}")
        f = (width_px / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width_px - 1) / 2.0], [0.0, f, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]])
        kw = {}
        if dist is not None:
            kw["dist"] = dist
        if R_body_cam is not None:
            kw["R_body_cam"] = R_body_cam
        if t_body_cam_m is not None:
            kw["t_body_cam_m"] = t_body_cam_m
        return cls(K=K, width_px=width_px, height_px=height_px, **kw)

    @classmethod
    def default(cls) -> "CameraModel":
        """The reference downward camera: 320×240, 50° horizontal FOV, no distortion."""
        return cls.from_fov()

    # -- intrinsics ---------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, as OpenCV's ``dsize``."""
        return (self.width_px, self.height_px)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def pixel_to_normalized(self, uv_px: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (x/z, y/z) of (N, 2) pixels."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return (uv - self.K[:2, 2]) / np.array([self.fx, self.fy])
        # OpenCV's default runs a fixed 5 iterations (~5e-4 px error at the corners with k1=-0.25);
        # iterate to convergence so that undistort ∘ distort is the identity to ~1e-9 px.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
        return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, criteria=crit).reshape(-1, 2)

    def normalized_to_pixel(self, xy: np.ndarray, distort: bool = True) -> np.ndarray:
        """Pixels of (N, 2) normalised coordinates; ``distort=False`` gives ideal-pinhole pixels."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if distort and self.has_distortion:
            pts = np.concatenate([xy, np.ones((len(xy), 1))], 1)
            uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
            return uv.reshape(-1, 2)
        return xy * np.array([self.fx, self.fy]) + self.K[:2, 2]

    def undistort_points(self, uv_px: np.ndarray) -> np.ndarray:
        """Distorted pixels → the pixels an ideal pinhole with the same ``K`` would see."""
        return self.normalized_to_pixel(self.pixel_to_normalized(uv_px), distort=False)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of (N, 3) points in the camera frame; returns ``(uv_px, in_front)``."""
        P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = P[:, 2]
        in_front = z > 1e-9
        xy = P[:, :2] / np.where(in_front, z, 1.0)[:, None]
        return self.normalized_to_pixel(xy), in_front

    def pixel_grid_rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame rays (x, y, 1) through every pixel centre, distortion removed."""
        u, v = np.meshgrid(np.arange(self.width_px, dtype=np.float64), np.arange(self.height_px, dtype=np.float64))
        xy = self.pixel_to_normalized(np.stack([u.ravel(), v.ravel()], 1))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        return rays.reshape(self.height_px, self.width_px, 3)

    # -- world geometry -----------------------------------------------------------------------
    def project_ned(self, points_ned: np.ndarray, R_ned_cam: np.ndarray, c_ned_m: np.ndarray):
        """Pixels of (N, 3) NED points seen from a camera at ``c_ned_m`` with attitude ``R_ned_cam``."""
        P = np.asarray(points_ned, dtype=np.float64).reshape(-1, 3) - np.asarray(c_ned_m)
        return self.project(P @ np.asarray(R_ned_cam))  # (R_ned_cam.T @ p.T).T

    def ground_intersection(
        self, uv_px: np.ndarray, R_ned_cam: np.ndarray, c_ned_m: np.ndarray, plane: Plane | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the rays through (N, 2) pixels meet the ground plane.

        Returns ``(points_ned, range_m)``: NED points (NaN where the ray misses, i.e. points away
        from or along the plane) and the distance along the ray from the camera centre.
        """
        plane = plane or Plane.flat()
        xy = self.pixel_to_normalized(uv_px)
        rays_cam = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        rays_ned = rays_cam @ np.asarray(R_ned_cam).T
        c = np.asarray(c_ned_m, dtype=np.float64)
        denom = rays_ned @ plane.normal_ned
        t = (plane.offset_m - plane.normal_ned @ c) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
        t = np.where(t > 0, t, np.nan)
        pts = c + t[:, None] * rays_ned
        return pts, t * np.linalg.norm(rays_ned, axis=1)

    def ground_point_below(
        self, uv_px: np.ndarray, R_ned_body: np.ndarray, height_m: float
    ) -> np.ndarray:
        """NED offsets, from the point straight below the vehicle, of the flat-ground points seen at
        (N, 2) pixels by a vehicle at ``height_m`` above flat ground with attitude ``R_ned_body``."""
        if not np.isfinite(height_m) or height_m <= 0:
            raise ValueError(f"height_m must be finite and > 0, got {height_m}")
        R_ned_cam, c = camera_pose(np.array([0.0, 0.0, -height_m]), R_ned_body, self)
        pts, _ = self.ground_intersection(uv_px, R_ned_cam, c)
        return pts
