"""Optical flow for surface roughness (Ho et al. 2015, section II-A).

``CornerTracker.update(gray, t_s) -> FlowTracks`` (FAST + pyramidal LK, forward-backward check),
``GyroBuffer`` / ``integrate_rates`` → ``RotationEstimate`` (``R_b0_b1``),
``derotate(tracks, R_b0_b1, camera) -> DerotatedFlow`` (exact rotation homography),
``fit_planar_flow(points_px, flow_px, camera, dt_s, model=...) -> FlowFit`` (ε*, divergence, ...).
Pure math on numpy arrays: no camera capture, MAVLink or clocks here.
"""
from .derotate import (
    DerotatedFlow,
    camera_rotation,
    derotate,
    derotate_small_angle,
    rotation_homography,
    rotation_prior_homography,
)
from .gyro import GyroBuffer, RotationEstimate, integrate_rates
from .planar_fit import MODELS, FlowFit, fit_planar_flow
from .track import CornerTracker, FlowTracks, bucket_corners, fast_scores

__all__ = [
    "CornerTracker",
    "FlowTracks",
    "bucket_corners",
    "fast_scores",
    "GyroBuffer",
    "RotationEstimate",
    "integrate_rates",
    "DerotatedFlow",
    "derotate",
    "derotate_small_angle",
    "rotation_homography",
    "rotation_prior_homography",
    "camera_rotation",
    "FlowFit",
    "fit_planar_flow",
    "MODELS",
]
