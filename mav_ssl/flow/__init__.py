"""Optical flow for surface roughness (Ho et al. 2015, section II-A).

``CornerTracker.update(gray, t_s, prior_homography=None) -> FlowTracks`` (FAST + pyramidal LK,
forward-backward check), ``GyroBuffer`` / ``integrate_rates`` → ``RotationEstimate``
(``R_b0_b1``), ``derotate(tracks, R_b0_b1, camera) -> DerotatedFlow`` (exact rotation
homography), ``fit_planar_flow(points_px, flow_px, camera, dt_s, model=...) -> FlowFit``
(ε*, divergence, ventral flow, slope). Pure math on numpy arrays: no capture, MAVLink or clocks.

One frame of the loop::

    rot = gyro.integrate(t_prev, t)                      # gyro between the two capture times
    tracks = tracker.update(gray, t, prior_homography=rotation_prior_homography(rot, camera))
    flow = derotate(tracks, rot, camera)                 # valid tracks always have t0_s == t_prev
    fit = fit_planar_flow(flow.points0_px, flow.flow_px, camera, flow.dt_s, rng=generator)

Every stage passes ``valid=False`` and its reason on to the next instead of raising.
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
