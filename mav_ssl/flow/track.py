"""Sparse optical flow between consecutive frames: FAST corners + pyramidal Lucas-Kanade.

Ho et al. (2015, section II-A) compute the flow field from FAST corners tracked with Lucas-Kanade;
this module does that with three additions a real camera needs:

* a **corner budget**: the FAST threshold adapts (damped, multiplicative) toward a target number of
  raw detections, and **grid bucketing** keeps the strongest corners per cell round-robin, so the
  corners spread over the image (the planar fit needs spread; a textured patch in one corner would
  otherwise take the whole budget);
* a **forward-backward check** (track to the new frame and back; reject a track whose return
  misses its start by more than ``fb_max_px``), which removes occlusions and drifting tracks;
* **frame checks before any work**: wrong array type, black, saturated, textureless and frozen
  (bit-identical to the previous frame, as a stuck camera driver re-delivers its last buffer; real
  sensor noise makes two real frames never identical) frames give ``valid=False`` with a reason.
  The tracker never raises for per-frame data; after a bad frame it re-seeds from the next good one.

Pixels are the raw (distorted) image pixels, (column, row), pixel centres at integers.

Reasons (``FlowTracks.reason`` starts with one of): ``"first frame"``, ``"re-seeded"``,
``"not an image"``, ``"bad time"``, ``"black frame"``, ``"saturated frame"``,
``"textureless frame"``, ``"frozen frame"``, ``"too few tracks"``; ``""`` when valid.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["FlowTracks", "CornerTracker", "fast_scores", "bucket_corners"]

# Bresenham circle of radius 3 used by FAST-9/16, in the cyclic order OpenCV uses (dx, dy).
_CIRCLE16 = np.array(
    [(0, -3), (1, -3), (2, -2), (3, -1), (3, 0), (3, 1), (2, 2), (1, 3),
     (0, 3), (-1, 3), (-2, 2), (-3, 1), (-3, 0), (-3, -1), (-2, -2), (-1, -3)],
    dtype=np.intp,
)


@dataclass(frozen=True, eq=False)
class FlowTracks:
    """Corners tracked from the previous accepted frame (time ``t0_s``) to this one (``t1_s``).

    Attributes
    ----------
    points0_px : (N, 2) float32, raw (distorted) pixel positions in the previous frame.
    points1_px : (N, 2) float32, the same corners found in the current frame: the forward track
        ``p1`` corrected by half the forward-backward discrepancy, ``p1 + (p0 - back(p1)) / 2``,
        so that ``flow_px`` is the mean of the forward and backward displacement estimates.
    flow_px : (N, 2) float32, ``points1_px - points0_px`` (px per frame interval).
    quality : (N,) float32, forward-backward error in px: distance between a corner and where it
        lands after tracking forward and back again. Smaller is better; every kept track has
        ``quality <= fb_max_px``.
    n_detected : int, corners detected (after bucketing) in the previous frame that were tracked.
    t0_s, t1_s : float, capture times of the previous and current frame (s).
    valid : bool; when False the arrays may be empty and ``reason`` says why.
    reason : str, empty when valid.
    """

    points0_px: np.ndarray
    points1_px: np.ndarray
    flow_px: np.ndarray
    quality: np.ndarray
    n_detected: int
    t0_s: float
    t1_s: float
    valid: bool
    reason: str = ""

    @property
    def n_tracks(self) -> int:
        return int(len(self.points0_px))

    @property
    def dt_s(self) -> float:
        return float(self.t1_s - self.t0_s)

    @classmethod
    def invalid(cls, reason: str, t0_s: float = float("nan"), t1_s: float = float("nan"),
                n_detected: int = 0) -> "FlowTracks":
        e2 = np.zeros((0, 2), np.float32)
        return cls(e2, e2.copy(), e2.copy(), np.zeros(0, np.float32), int(n_detected),
                   float(t0_s), float(t1_s), False, reason)


def fast_scores(gray: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """FAST-9 corner score at integer pixel positions, vectorised over corners.

    The score is the largest ``t`` such that 9 contiguous pixels of the radius-3 circle are all
    brighter than ``centre + t`` or all darker than ``centre - t`` (OpenCV's ``cornerScore`` up to
    its off-by-one). ``cv2.KeyPoint.response`` carries the same number, but reading it needs a
    Python loop over the keypoints; this needs none.

    Parameters
    ----------
    gray : (H, W) uint8 image.
    points_px : (N, 2) pixel positions (column, row), at least 3 px from the border.

    Returns
    -------
    (N,) int16 scores.
    """
    p = np.rint(points_px).astype(np.intp)
    flat = gray.ravel()
    base = p[:, 1] * gray.shape[1] + p[:, 0]
    offsets = _CIRCLE16[:, 1] * gray.shape[1] + _CIRCLE16[:, 0]
    offsets = np.concatenate([offsets, offsets[:8]])  # cyclic extension: arcs wrap around
    ring = flat[base[:, None] + offsets].astype(np.int16)  # (N, 24)
    d = ring - flat[base].astype(np.int16)[:, None]
    # Minimum over each 9-long cyclic arc by doubling (min of 2, 4, 8, then 9 consecutive), for
    # bright (d) and dark (-d) arcs; the score is the best arc of either kind.
    best = None
    for dd in (d, -d):
        m2 = np.minimum(dd[:, :-1], dd[:, 1:])  # (N, 23)
        m4 = np.minimum(m2[:, :-2], m2[:, 2:])  # (N, 21)
        m8 = np.minimum(m4[:, :-4], m4[:, 4:])  # (N, 17)
        m9 = np.minimum(m8[:, :16], dd[:, 8:24]).max(axis=1)  # arcs starting at 0..15
        best = m9 if best is None else np.maximum(best, m9)
    # OpenCV's score is the largest threshold that still passes the strict test (> t), one less.
    return (best - 1).astype(np.int16)


def bucket_corners(points_px: np.ndarray, scores: np.ndarray, image_size: tuple[int, int],
                   grid: tuple[int, int], max_corners: int) -> np.ndarray:
    """Indices of at most ``max_corners`` corners spread over a ``grid`` of cells.

    Cells are filled round-robin: every cell's strongest corner first, then every cell's second
    strongest, and so on, so a cell with few corners keeps all it has and the rest of the budget
    goes to richer cells. Vectorised: one sort by (cell, -score), the rank within the cell from the
    cell's first index, one sort by (rank, -score).

    Parameters
    ----------
    points_px : (N, 2) float pixel positions (column, row).
    scores : (N,) corner strength, larger is stronger.
    image_size : (width, height) in pixels.
    grid : (columns, rows) of cells.
    max_corners : budget.

    Returns
    -------
    (M,) intp indices into ``points_px``, M <= max_corners, strongest-rank first.
    """
    n = len(points_px)
    if n == 0:
        return np.zeros(0, np.intp)
    w, h = image_size
    gx, gy = grid
    # Points are inside the image (>= 0), so only the upper edge needs clamping.
    cx = np.minimum((points_px[:, 0] * (gx / w)).astype(np.intp), gx - 1)
    cy = np.minimum((points_px[:, 1] * (gy / h)).astype(np.intp), gy - 1)
    cell = cy * gx + cx
    neg = -np.asarray(scores, dtype=np.float64)
    order = np.lexsort((neg, cell))
    cell_sorted = cell[order]
    first = np.searchsorted(cell_sorted, cell_sorted, side="left")
    rank = np.empty(n, np.intp)
    rank[order] = np.arange(n) - first
    keep = np.lexsort((neg, rank))
    return keep[:max_corners]


def _apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 1, 2) float32 points mapped by a 3x3 homography (points behind it stay where they are)."""
    p = pts.reshape(-1, 2).astype(np.float64)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[:, 2:3]
    out = np.where(w > 1e-9, q[:, :2] / np.where(w > 1e-9, w, 1.0), p)
    return np.ascontiguousarray(out.reshape(-1, 1, 2), dtype=np.float32)


class CornerTracker:
    """FAST corners with a budget, tracked by pyramidal Lucas-Kanade with a forward-backward check.

    Parameters
    ----------
    max_corners : corner budget per frame (after bucketing).
    grid : (columns, rows) of bucketing cells.
    fast_threshold : initial FAST threshold (grey levels); it adapts per frame.
    min_threshold, max_threshold : bounds of the adaptive threshold.
    detect_ratio : the threshold aims at ``detect_ratio * max_corners`` raw detections, so that
        bucketing has a choice in every cell.
    adapt_gain : exponent of the damped multiplicative threshold update
        ``t <- t * (n_raw / target) ** adapt_gain`` (step limited to a factor 0.7..1.4 per frame,
        no change within 0.8..1.25 of the target). The FAST count falls roughly as t**-2..-3, so a
        gain of 0.25 keeps the loop gain below 1 (no oscillation).
    win_size : LK window (px). 9x9 tracks sub-pixel shifts of real textures as well as 15x15 here
        (median error ~0.05 px either way) at a third of the cost (~0.6 vs ~2.2 ms per direction
        for 150 corners on one core).
    max_level : LK pyramid levels above the base without a prior (3: displacements up to ~60 px).
    max_level_with_prior : levels when ``update`` gets a prior homography: the prior removes the
        rotation, but what is left — translational flow — reaches ~17 px/frame at 2 m and 3 m/s,
        beyond what 2 levels of a 9x9 window capture (eval flow: ε* ~3.5 px on clear ground
        there with 2 levels), so the default keeps 3. Without a prior, even 3 levels are not
        enough under fast rotation (wrong, forward-backward-consistent matches).
    fb_max_px : maximum forward-backward error of a kept track (px).
    min_corners : fewer detections than this at ``min_threshold`` → "textureless frame".
    min_tracks : fewer surviving tracks → "too few tracks" (arrays still returned).
    black_mean, saturated_mean : mean grey level below/above which a frame is black/saturated.
    saturated_fraction : fraction of pixels at 255 above which a frame is saturated.
    min_std : grey-level standard deviation below which a frame is textureless.
    lk_iterations, lk_epsilon_px : LK stopping criteria per pyramid level (10 iterations or a step
        below 0.03 px: as accurate here as 20 / 0.01, ~10 % faster).
    """

    def __init__(
        self,
        max_corners: int = 150,
        grid: tuple[int, int] = (4, 4),
        fast_threshold: float = 20.0,
        min_threshold: float = 5.0,
        max_threshold: float = 120.0,
        detect_ratio: float = 2.0,
        adapt_gain: float = 0.25,
        win_size: tuple[int, int] = (9, 9),
        max_level: int = 3,
        max_level_with_prior: int = 3,
        fb_max_px: float = 0.5,
        min_corners: int = 10,
        min_tracks: int = 10,
        black_mean: float = 10.0,
        saturated_mean: float = 245.0,
        saturated_fraction: float = 0.5,
        min_std: float = 2.0,
        lk_iterations: int = 10,
        lk_epsilon_px: float = 0.03,
    ):
        if int(max_corners) != max_corners or max_corners <= 0:
            raise ValueError(f"max_corners must be a positive integer, got {max_corners!r}")
        if len(grid) != 2 or min(grid) < 1 or any(int(g) != g for g in grid):
            raise ValueError(f"grid must be two positive integers (columns, rows), got {grid!r}")
        if not 1 <= min_threshold <= fast_threshold <= max_threshold <= 254:
            raise ValueError(
                "need 1 <= min_threshold <= fast_threshold <= max_threshold <= 254, got "
                f"{min_threshold}, {fast_threshold}, {max_threshold}")
        if detect_ratio < 1.0:
            raise ValueError(f"detect_ratio must be >= 1, got {detect_ratio}")
        if not 0.0 <= adapt_gain <= 1.0:
            raise ValueError(f"adapt_gain must be in [0, 1], got {adapt_gain}")
        if len(win_size) != 2 or min(win_size) < 3 or any(int(v) % 2 == 0 for v in win_size):
            raise ValueError(f"win_size must be two odd integers >= 3, got {win_size!r}")
        for name, lv in (("max_level", max_level), ("max_level_with_prior", max_level_with_prior)):
            if int(lv) != lv or lv < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {lv!r}")
        if not fb_max_px > 0:
            raise ValueError(f"fb_max_px must be > 0, got {fb_max_px}")
        if min_corners < 1 or min_tracks < 1:
            raise ValueError(f"min_corners and min_tracks must be >= 1, got {min_corners}, {min_tracks}")
        if not 0 <= black_mean < saturated_mean <= 255:
            raise ValueError(f"need 0 <= black_mean < saturated_mean <= 255, got {black_mean}, {saturated_mean}")
        if not 0 < saturated_fraction <= 1:
            raise ValueError(f"saturated_fraction must be in (0, 1], got {saturated_fraction}")
        if lk_iterations < 1 or not lk_epsilon_px > 0:
            raise ValueError(f"need lk_iterations >= 1 and lk_epsilon_px > 0, got {lk_iterations}, {lk_epsilon_px}")
        self.max_corners = int(max_corners)
        self.grid = (int(grid[0]), int(grid[1]))
        self.fast_threshold = float(fast_threshold)
        self.min_threshold = float(min_threshold)
        self.max_threshold = float(max_threshold)
        self.detect_ratio = float(detect_ratio)
        self.adapt_gain = float(adapt_gain)
        self.win_size = (int(win_size[0]), int(win_size[1]))
        self.max_level = int(max_level)
        self.max_level_with_prior = int(max_level_with_prior)
        self.fb_max_px = float(fb_max_px)
        self.min_corners = int(min_corners)
        self.min_tracks = int(min_tracks)
        self.black_mean = float(black_mean)
        self.saturated_mean = float(saturated_mean)
        self.saturated_fraction = float(saturated_fraction)
        self.min_std = float(min_std)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(lk_iterations),
                          float(lk_epsilon_px))
        # Corners closer to the border than this cannot be scored (FAST circle radius 3) and track
        # poorly (the LK window would leave the image).
        self._border_px = max(3, max(self.win_size) // 2)
        self._fast = cv2.FastFeatureDetector_create(int(round(fast_threshold)), True)
        self.threshold_ = self.fast_threshold  # current adaptive FAST threshold
        self.n_raw_ = 0  # raw FAST detections in the last checked frame, before bucketing
        self._last_raw: np.ndarray | None = None
        self._had_bad_frame = False
        self._clear_tracking()

    # -- state --------------------------------------------------------------------------------
    def _clear_tracking(self) -> None:
        self._prev_img: np.ndarray | None = None
        self._prev_pts: np.ndarray | None = None  # (M, 1, 2) float32
        self._prev_t: float | None = None
        self._prev_shape: tuple[int, int] | None = None

    def reset(self) -> None:
        """Forget the previous frame; the next frame re-seeds (``reason="first frame"``)."""
        self._clear_tracking()
        self._last_raw = None
        self._had_bad_frame = False
        self.threshold_ = self.fast_threshold

    def _bad(self, reason: str, t_s: float) -> FlowTracks:
        t0 = self._prev_t if self._prev_t is not None else float("nan")
        self._clear_tracking()
        self._had_bad_frame = True
        return FlowTracks.invalid(reason, t0, t_s)

    # -- per frame ----------------------------------------------------------------------------
    def _check_frame(self, gray) -> str:
        if not isinstance(gray, np.ndarray):
            return f"not an image: expected an HxW uint8 numpy array, got {type(gray).__name__}"
        if gray.ndim != 2 or gray.dtype != np.uint8:
            return f"not an image: expected HxW uint8 gray, got shape {gray.shape} dtype {gray.dtype}"
        h, w = gray.shape
        min_side = 2 * self._border_px + 8
        if h < min_side or w < min_side:
            return f"not an image: {w}x{h} is smaller than {min_side}x{min_side}"
        return ""

    def _detect(self, gray: np.ndarray, threshold: float) -> np.ndarray:
        self._fast.setThreshold(int(round(threshold)))
        kps = self._fast.detect(gray)
        if len(kps) == 0:
            return np.zeros((0, 2), np.float32)
        pts = cv2.KeyPoint_convert(kps).reshape(-1, 2)
        h, w = gray.shape
        b = self._border_px
        inside = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
        return pts[inside]

    def update(self, gray: np.ndarray, t_s: float, prior_homography: np.ndarray | None = None) -> FlowTracks:
        """Track the previous accepted frame's corners into ``gray`` (captured at ``t_s``).

        Never raises for bad frame data: a bad frame returns ``valid=False`` with a reason and the
        next good frame re-seeds the tracker.

        Parameters
        ----------
        gray : (H, W) uint8 image.
        t_s : capture time (s), increasing from frame to frame.
        prior_homography : optional (3, 3) homography mapping pixels of the previous frame to
            where they are expected in this one, typically the gyro-measured rotation
            (:func:`mav_ssl.flow.derotate.rotation_prior_homography`). It is only LK's starting
            point, in both directions (forward from ``H p0``, backward from ``p1 - (H p0 - p0)``): with fast
            rotation the raw displacement can exceed what the pyramid captures, and LK then settles
            on a wrong but forward-backward consistent match in repetitive texture. A non-finite or
            degenerate prior is ignored (the tracker then starts from zero flow).

        Raises
        ------
        ValueError if ``prior_homography`` is not (3, 3) (a programming error).
        """
        H = None
        if prior_homography is not None:
            H = np.asarray(prior_homography, dtype=np.float64)
            if H.shape != (3, 3):
                raise ValueError(f"prior_homography must be a (3, 3) array, got shape {H.shape}")
            if not np.all(np.isfinite(H)) or not np.any(H[:2, :2]):
                H = None
        reason = self._check_frame(gray)
        try:
            t_s = float(t_s)
        except (TypeError, ValueError):
            return self._bad(f"bad time: {t_s!r} is not a number", float("nan"))
        if reason:
            return self._bad(reason, t_s)
        if not np.isfinite(t_s):
            return self._bad(f"bad time: t_s={t_s}", t_s)
        if self._prev_t is not None and not t_s > self._prev_t:
            return self._bad(f"bad time: t_s={t_s} is not after the previous frame's {self._prev_t}", t_s)
        if self._prev_shape is not None and gray.shape != self._prev_shape:
            self._clear_tracking()  # a size change is not an error of this frame: re-seed from it

        mean, std = (float(v[0, 0]) for v in cv2.meanStdDev(gray))
        if mean < self.black_mean:
            self._last_raw = None
            return self._bad(f"black frame: mean grey {mean:.1f} < {self.black_mean:g}", t_s)
        sat = 0.0
        if mean > self.saturated_mean or mean > 128:
            sat = np.count_nonzero(gray == 255) / gray.size
        if mean > self.saturated_mean or sat > self.saturated_fraction:
            self._last_raw = None
            return self._bad(
                f"saturated frame: mean grey {mean:.1f}, {100 * sat:.0f}% of pixels at 255", t_s)
        if std < self.min_std:
            self._last_raw = None
            return self._bad(f"textureless frame: grey-level std {std:.2f} < {self.min_std:g}", t_s)
        if self._last_raw is not None and self._last_raw.shape == gray.shape and np.array_equal(gray, self._last_raw):
            return self._bad("frozen frame: bit-identical to the previous frame", t_s)
        self._last_raw = gray.copy()

        # Corners of this frame, to be tracked into the next one.
        target = self.detect_ratio * self.max_corners
        pts = self._detect(gray, self.threshold_)
        n_raw = len(pts)
        self.n_raw_ = n_raw
        if n_raw < self.min_corners and self.threshold_ > self.min_threshold:
            pts = self._detect(gray, self.min_threshold)
            n_raw_min = len(pts)
        else:
            n_raw_min = n_raw
        # Damped multiplicative update toward the target (Paparazzi's fast9 adaptive threshold
        # steps by one grey level per frame; this converges faster and cannot oscillate wildly).
        ratio = max(n_raw, 1) / target
        step = 1.0 if 0.8 <= ratio <= 1.25 else ratio ** self.adapt_gain  # dead band: no chatter
        step = min(max(step, 0.7), 1.4)
        self.threshold_ = float(min(max(self.threshold_ * step, self.min_threshold), self.max_threshold))
        if n_raw_min < self.min_corners:
            return self._bad(
                f"textureless frame: {n_raw_min} FAST corners at threshold {self.min_threshold:g} "
                f"< {self.min_corners}", t_s)
        keep = bucket_corners(pts, fast_scores(gray, pts), (gray.shape[1], gray.shape[0]),
                              self.grid, self.max_corners)
        pts = np.ascontiguousarray(pts[keep].reshape(-1, 1, 2), dtype=np.float32)

        # The pyramid cannot be built once and handed to calcOpticalFlowPyrLK from Python: the
        # binding rejects buildOpticalFlowPyramid's output (opencv/opencv#4777, still open), so LK
        # builds the pyramids itself from the two images on each call.
        img = self._last_raw  # our own copy: the caller may reuse its buffer

        if self._prev_img is None:
            reason = "re-seeded after a bad frame" if self._had_bad_frame else "first frame"
            result = FlowTracks.invalid(reason, float("nan"), t_s)
        else:
            result = self._track(self._prev_img, img, t_s, H)
        self._had_bad_frame = False
        self._prev_img = img
        self._prev_pts, self._prev_t, self._prev_shape = pts, t_s, gray.shape
        return result

    def _track(self, img0: np.ndarray, img1: np.ndarray, t1_s: float, H: np.ndarray | None) -> FlowTracks:
        p0 = self._prev_pts
        t0_s = self._prev_t
        n_det = len(p0)
        levels = self.max_level if H is None else self.max_level_with_prior
        lk = dict(winSize=self.win_size, maxLevel=levels, criteria=self._criteria)
        if H is None:
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, None, **lk)
            # Backward from scratch, not from p0 as initial guess: a guess at the answer would bias
            # the check toward passing drifted tracks on repetitive texture.
            p0b, st0, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, None, **lk)
        else:
            guess1 = _apply_homography(H, p0)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, guess1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            # Backward from p1 minus the predicted displacement (~ H^-1 p1 for a smooth prior), not
            # from p0 itself: no bias toward passing the check.
            guess0 = np.ascontiguousarray(p1 - (guess1 - p0), dtype=np.float32)
            p0b, st0, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, guess0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        p0 = p0.reshape(-1, 2)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - p0, axis=1)
        h, w = self._prev_shape
        ok = (
            (st1.ravel() == 1) & (st0.ravel() == 1) & (fb <= self.fb_max_px)
            & np.isfinite(p1).all(axis=1)
            & (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        )
        # Symmetric estimate: the mean of the forward displacement (p1 - p0) and the backward one
        # (p1 - back(p1)). Two LK solutions on the same pair, with partly independent errors; the
        # mean is ~8 % more accurate on rendered flights, for one vector operation.
        p1 = p1 + 0.5 * (p0 - p0b.reshape(-1, 2))
        p0, p1, fb = p0[ok], p1[ok], fb[ok].astype(np.float32)
        flow = (p1 - p0).astype(np.float32)
        n = len(p0)
        valid = n >= self.min_tracks
        reason = "" if valid else (
            f"too few tracks: {n} of {n_det} passed the forward-backward check (< {self.min_tracks})")
        return FlowTracks(p0.astype(np.float32), p1.astype(np.float32), flow, fb, n_det, float(t0_s),
                          float(t1_s), bool(valid), reason)
