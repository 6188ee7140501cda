"""Fusion of the two ground maps into one landing-cost map and safe mask (pure functions).

Inputs (any one may be missing):

* the appearance path's dense roughness map ε̂ (Ho et al. 2015; ``RoughnessMap.to_image()``,
  (H, W), px/frame like the flow roughness it was trained on) and its uncertainty, the Shannon
  entropy H of the texton learner (a scalar for the frame or an (H, W) map, bits, as
  ``mav_ssl.appearance`` reports it);
* the surfaces path's ground probability p_ground ((H, W) in [0, 1], ``SurfaceMap.p_ground``).

Rule (conservative, documented in docs/surfaces.md):

1. each source becomes an obstacle belief in [0, 1]: appearance ``b_a = σ((ε̂ - ε_thr) / ε_scale)``
   (logistic: 0.5 at the roughness threshold), surfaces ``b_s = 1 - p_ground``;
2. the appearance learner's uncertainty ``h = H / H_max`` discounts its belief toward the other
   source's (toward 0.5 when it is alone): ``b_a' = (1 - h) b_a + h b_s`` — a learner that does not
   know neither vetoes nor certifies;
3. the fused belief is the **maximum** ``b = max(b_a', b_s)``: a place is as unsafe as the more
   pessimistic (confident) source says; a confident obstacle in either map cannot be averaged away;
4. cost ``c = b + w_u (1 - |2b - 1|)(1 - b)`` (doubt about the fused belief costs), then
   ``cost = c + w_h h (1 - c)`` (the learner's doubt costs): in [0, 1], non-decreasing in ε̂, in
   1 - p_ground and in h (h: for a fixed b; on the safe side, where b_a <= b_s, b does not
   depend on h) — w_u <= 0.5 keeps c monotone in b;
5. ``safe = (b < unsafe_belief) & (cost <= max_cost)``, optionally eroded by the vehicle's
   footprint (``footprint_safe``); the landing-site choice picks among safe pixels by cost.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["LandingMaps", "roughness_belief", "fuse_landing_maps", "footprint_safe"]


@dataclass(frozen=True, eq=False)
class LandingMaps:
    """Fused landing maps of one frame.

    Attributes
    ----------
    cost : (H, W) float32 in [0, 1], landing cost (0 best).
    safe : (H, W) bool, acceptable landing pixels.
    obstacle_belief : (H, W) float32 in [0, 1], fused belief b.
    uncertainty : (H, W) float32 in [0, 1], max(1 - |2b - 1|, h).
    sources : names of the maps used ("appearance", "surfaces").
    """

    cost: np.ndarray
    safe: np.ndarray
    obstacle_belief: np.ndarray
    uncertainty: np.ndarray
    sources: tuple


def roughness_belief(roughness, threshold_px: float, scale_px: float) -> np.ndarray:
    """Obstacle belief σ((ε̂ - threshold) / scale) of a roughness map (float32, NaN → 0.5)."""
    if not (np.isfinite(threshold_px) and np.isfinite(scale_px) and scale_px > 0):
        raise ValueError(f"need a finite threshold and scale > 0, got {threshold_px}, {scale_px}")
    r = np.asarray(roughness, dtype=np.float64)
    b = 0.5 * (1.0 + np.tanh(0.5 * (r - threshold_px) / scale_px))  # logistic, overflow-free
    return np.where(np.isfinite(r), b, 0.5).astype(np.float32)


def fuse_landing_maps(
    roughness=None,
    ground_prob=None,
    entropy=None,
    *,
    roughness_threshold_px: float = 1.0,
    roughness_scale_px: float = 0.25,
    max_entropy: float = 1.0,
    uncertainty_weight: float = 0.5,
    entropy_weight: float = 0.5,
    unsafe_belief: float = 0.5,
    max_cost: float = 0.6,
) -> LandingMaps:
    """Fuse the appearance roughness map and the surfaces ground probability (see module notes).

    Parameters
    ----------
    roughness : (H, W) ε̂ (px/frame) or None.
    ground_prob : (H, W) p_ground in [0, 1] or None.
    entropy : scalar or (H, W) entropy of the appearance learner (bits), or None (= certain).
    roughness_threshold_px, roughness_scale_px : the logistic of step 1.
    max_entropy : H_max, the entropy of "no idea" in bits (log2 of the number of classes: 1 for two).
    uncertainty_weight : w_u in [0, 0.5].
    entropy_weight : w_h in [0, 1].
    unsafe_belief : belief at and above which a pixel is unsafe.
    max_cost : cost above which a pixel is unsafe.
    """
    if roughness is None and ground_prob is None:
        raise ValueError("fuse_landing_maps needs a roughness map, a ground probability map, or both")
    if not 0.0 <= uncertainty_weight <= 0.5:
        raise ValueError(f"uncertainty_weight must be in [0, 0.5] (cost monotone in belief), got {uncertainty_weight}")
    if not max_entropy > 0:
        raise ValueError(f"max_entropy must be > 0, got {max_entropy}")
    if not 0.0 <= entropy_weight <= 1.0:
        raise ValueError(f"entropy_weight must be in [0, 1], got {entropy_weight}")
    b_s = None
    shapes = set()
    if ground_prob is not None:
        p = np.asarray(ground_prob, dtype=np.float64)
        fin = p[np.isfinite(p)]
        if np.any(fin < 0) or np.any(fin > 1):
            raise ValueError("ground_prob must lie in [0, 1]")
        b_s = np.where(np.isfinite(p), 1.0 - p, 0.5)
        shapes.add(p.shape)
    if roughness is not None:
        shapes.add(np.shape(roughness))
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"maps must be (H, W) and of one size, got {sorted(shapes)}")
    h = 0.0
    if roughness is not None:
        r = np.asarray(roughness, dtype=np.float64)
        b_a = roughness_belief(r, roughness_threshold_px, roughness_scale_px).astype(np.float64)
        if entropy is not None:
            h = np.clip(np.asarray(entropy, dtype=np.float64) / max_entropy, 0.0, 1.0)
            h = np.where(np.isfinite(h), h, 1.0)
        b_a = (1.0 - h) * b_a + h * (b_s if b_s is not None else 0.5)
    names = tuple(n for n, m in (("appearance", roughness), ("surfaces", ground_prob)) if m is not None)
    if roughness is not None and b_s is not None:
        b = np.maximum(b_a, b_s)
    else:
        b = b_a if roughness is not None else b_s
    doubt = 1.0 - np.abs(2.0 * b - 1.0)
    c = b + uncertainty_weight * doubt * (1.0 - b)
    cost = c + entropy_weight * h * (1.0 - c)
    u = np.maximum(doubt, h)
    safe = (b < unsafe_belief) & (cost <= max_cost)
    return LandingMaps(cost.astype(np.float32), safe, b.astype(np.float32), np.broadcast_to(u, b.shape).astype(np.float32), names)


def footprint_safe(safe: np.ndarray, radius_px: float) -> np.ndarray:
    """Pixels whose whole disc of ``radius_px`` is safe (erosion; outside the image counts unsafe)."""
    s = np.asarray(safe, dtype=bool)
    if radius_px < 0:
        raise ValueError(f"radius_px must be >= 0, got {radius_px}")
    r = int(np.ceil(radius_px))
    if r == 0:
        return s.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(s.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
