"""Texton dictionary learned online in flight: a Kohonen self-organising map or mini-batch k-means.

Textons are cluster centres of normalised image patches (Ho et al. 2015 §II-B.1; Varma & Zisserman).
An image is described by its *texton distribution*: N random patches from a window, each assigned
to its nearest texton, histogram normalised by N (a maximum-likelihood estimate of the texton
probabilities).

Learning
--------
``partial_fit(image)`` draws ``n_patches`` random patches from the window and moves the textons:

``method="som"`` (Kohonen)
    the textons sit on a 2-D map (``som_shape``, default near-square: 5 × 6 for 30).  Each patch
    pulls its best-matching unit *and its map neighbours* (Gaussian of the map distance, width σ)
    toward it with learning rate η.  One frame's patches update together (the batch-SOM rule):
    unit k moves to ``c_k + λ_k (x̄_k - c_k)`` with ``x̄_k`` the neighbourhood-weighted batch mean and
    ``λ_k = 1 - (1 - η)^(S_k)`` (``S_k`` the summed neighbourhood weight), which is what S_k
    sequential Kohonen steps toward ``x̄_k`` give.  η and σ decay geometrically over
    ``decay_patches`` patches, then η keeps decaying as 1/t (Robbins–Monro), so the map settles.
``method="kmeans"``
    mini-batch k-means (Sculley 2010): k-means++ start, per-centre counts, step ``m_k / n_k``.

Convergence and freezing
------------------------
Every ``check_patches`` patches the dictionary measures ``change_``: the fraction of a reservoir
of recently seen patches whose nearest texton differs from the one the previous check's
dictionary gave.  That is what matters downstream (a histogram changes only when labels do).
Once ``n_patches_seen_ >= min_patches`` and ``change_ <= tol`` at ``patience`` consecutive checks
the dictionary freezes (``frozen_``), or at ``max_patches`` regardless (``freeze_reason_`` says
which).  At each check it also measures ``novelty_d2_``, the distance beyond which a patch matches
no texton (the uncertainty uses the fraction of such patches).  ``version_``
counts the updates that changed the textons: a histogram computed under another version is stale.
``AppearanceSSL`` handles that by recomputing its stored training histograms from the raw patches
it keeps and refitting the learners (see ``mav_ssl.appearance.online``).

Nearest texton, vectorised
--------------------------
With the feature ``x = (p - μ)/s``, ``‖x - c‖² = ‖x‖² - 2 x·c + ‖c‖²`` and ``‖x‖²`` does not depend
on c, so the nearest texton maximises ``x·c - ‖c‖²/2``; multiplying by ``s > 0``:
``p·c_Y - μ Σc_Y - s ‖c‖²/2 (+ s·a·c_a)`` (``a`` the absolute features: brightness, chroma) — one
(K × (d+2+|a|)) @ ((d+2+|a|) × n) product with the patch
matrix of :class:`~mav_ssl.appearance.patches.PatchSet`, no per-patch division; the arg-max over
the K rows is one integer reduction (``_argmax_positive_packed``).  The random patches of a frame
and the dense grid of the map build identical patch columns, so both label a patch identically.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.base import BaseEstimator

from . import patches as _p
from ._io import load_npz, save_npz

__all__ = ["TextonDictionary", "TextonGrid", "texton_histogram"]

METHODS = ("som", "kmeans")


def texton_histogram(labels: np.ndarray, n_textons: int) -> np.ndarray:
    """Normalised texton histogram of a set of labels: (n_textons,) float64, sums to 1 (labels non-empty)."""
    labels = np.asarray(labels).reshape(-1)
    if labels.size == 0:
        raise ValueError("cannot build a texton histogram from 0 patches")
    return np.bincount(labels, minlength=n_textons).astype(np.float64) / labels.size


def _argmax_rows(S: np.ndarray) -> np.ndarray:
    """Row index of the maximum of each column of ``S`` (K, n); exact, ties to the first row."""
    return np.argmax(S, axis=0)


_K_BITS_MAX = 10  # at most 1024 textons: the index bits then leave 13 of float32's 23 mantissa bits


def _k_bits(n_rows: int) -> int:
    """Low mantissa bits that carry a row index < n_rows in _argmax_positive_packed (>= 1)."""
    if n_rows < 1:
        raise ValueError(f"n_rows={n_rows} should be >= 1")
    return max(1, (int(n_rows) - 1).bit_length())


def _argmax_positive_packed(S: np.ndarray, return_max: bool = False):
    """Row index of the maximum of each column of a *positive* float32 ``S`` (K, n); S is
    overwritten.

    Positive IEEE floats order like their bit patterns read as int32, so replacing the b =
    ceil(log2 K) lowest mantissa bits by the row index and taking an integer maximum over the rows
    gives the argmax in one vectorised reduction (~8x faster than numpy's argmax along a short
    axis).  Scores closer than 2**-(23-b) relative (2**-18 for K <= 32, 2**-17 for K <= 64) count
    as tied and go to the higher index — a texton that near is as good a match.
    """
    b = _k_bits(S.shape[0])
    if b > _K_BITS_MAX:
        raise ValueError(f"K={S.shape[0]} rows should be <= {1 << _K_BITS_MAX} for the packed argmax")
    I = S.view(np.int32)
    np.bitwise_and(I, np.int32(~((1 << b) - 1)), out=I)
    np.bitwise_or(I, np.arange(S.shape[0], dtype=np.int32)[:, None], out=I)
    top = I.max(axis=0)
    if return_max:   # the column maxima with their index bits cleared, as float32
        return (np.bitwise_and(top, np.int32((1 << b) - 1)).astype(np.intp),
                np.bitwise_and(top, np.int32(~((1 << b) - 1))).view(np.float32))
    return np.bitwise_and(top, np.int32((1 << b) - 1)).astype(np.intp)


@dataclass(frozen=True, eq=False)
class TextonGrid:
    """Nearest-texton labels of the patches on a regular grid of an image.

    Attributes
    ----------
    labels : (Hg, Wg) intp
        Texton index of the patch whose top-left pixel (of the pyramid level) is
        ``(origin_yx_px[0] + stride_px*i, origin_yx_px[1] + stride_px*j)``.
    stride_px, patch_px : int, pixels of the pyramid level
    origin_yx_px : (int, int), pixels of the pyramid level
    level_hw : (int, int), size of the pyramid level the patches come from
    scale : int, full-resolution pixels per level pixel (2^pyramid_level)
    d2 : (Hg, Wg) float64 or None
        Squared feature distance of each patch to its texton (``label_grid(return_d2=True)``).
    """

    labels: np.ndarray
    stride_px: int
    patch_px: int
    origin_yx_px: tuple[int, int]
    level_hw: tuple[int, int]
    scale: int = 1
    d2: np.ndarray | None = None

    def window_cells(self, window_px) -> tuple[slice, slice]:
        """Grid rows and columns of the patches lying wholly inside the centred window ``window_px``
        ((w, h) full-resolution px; None = whole image) — the patches a random sample of that
        window draws from."""
        Hg, Wg = self.labels.shape
        if window_px is None:
            return slice(0, Hg), slice(0, Wg)
        wl = (max(int(window_px[0]) // self.scale, 1), max(int(window_px[1]) // self.scale, 1))
        x0, y0, w, h = _p.central_window(self.level_hw, wl)
        if w < self.patch_px or h < self.patch_px:
            raise ValueError(f"window {w}x{h} px (pyramid level) is smaller than the {self.patch_px} px patch")
        (oy, ox), st = self.origin_yx_px, self.stride_px

        def span(lo, n, o, count):   # grid indices i with lo <= o + st*i and o + st*i + p <= lo + n
            i0 = max(0, -(-(lo - o) // st))
            i1 = min(count, (lo + n - self.patch_px - o) // st + 1)
            return slice(i0, max(i0, i1))
        return span(y0, h, oy, Hg), span(x0, w, ox, Wg)

    def patch_centres_px(self) -> tuple[np.ndarray, np.ndarray]:
        """Full-resolution pixel coordinates (row, column) of the grid patches' centres: (Hg,), (Wg,)."""
        Hg, Wg = self.labels.shape
        c = (self.patch_px - 1) / 2.0
        off = (self.scale - 1) / 2.0   # a level pixel is the mean of a scale x scale block
        return (self.scale * (self.origin_yx_px[0] + self.stride_px * np.arange(Hg) + c) + off,
                self.scale * (self.origin_yx_px[1] + self.stride_px * np.arange(Wg) + c) + off)


class TextonDictionary(BaseEstimator):
    """Online texton dictionary.

    Parameters
    ----------
    n_textons : int, default 30
    patch_px : int, default 6
        Patch side in pixels.
    method : {"som", "kmeans"}, default "som"
    color : {"gray", "yuv"}, default "gray"
    n_patches : int, default 100
        Patches drawn per ``partial_fit`` / ``transform`` call.
    window_px : (int, int) or None, default (160, 120)
        (width, height) of the centred window patches are drawn from; None = whole image.
        (160, 120) is the paper's central window of a 320 × 240 frame.
    contrast_eps : float, default 8.0
        Grey levels added in quadrature to each patch's standard deviation before dividing by it.
    chroma_scale : float, default 16.0
        yuv only: chroma difference (grey levels) that counts as one unit of feature.
    brightness_scale : float or None, default None
        None: the patch mean is normalised away with the contrast (the paper's textons).  A number:
        the mean is kept as one more feature, ``(mean - 128) / brightness_scale``, so a difference
        of ``brightness_scale`` grey levels counts as one unit (see :mod:`~mav_ssl.appearance.patches`).
    som_shape : (int, int) or None
        Map shape; None = the most square factorisation of ``n_textons``.
    learning_rate : (float, float), default (0.5, 0.005)
        η at the start and after ``decay_patches`` patches (SOM).
    sigma : (float, float) or None
        Neighbourhood width on the map, start and end, in map units; None = (max(som_shape)/2, 0.5).
    decay_patches : int, default 10000
        Patches over which η and σ decay (SOM); also the default ``min_patches``.
    tol : float, default 0.02
        Freeze when at most this fraction of reservoir patches changed texton since the last check ...
    patience : int, default 2
        ... at ``patience`` consecutive checks.
    check_patches : int, default 2000
        Patches between convergence checks.
    min_patches, max_patches : int or None
        No freezing before ``min_patches`` (None = ``decay_patches``); forced freeze at ``max_patches``
        (None = never).
    init : {"pca", "random"}, default "pca"
        SOM start: the map spread over the first batch's two principal axes, or random patches of
        the first batch.  (k-means always starts with k-means++.)
    init_patches : int, default 300
        Patches collected before the textons are initialised from them (the first updates only
        collect; the dictionary counts as fitted once initialised).
    novelty_quantile : float, default 0.99
        A patch farther from its nearest texton than this quantile of the distances of the
        patches the dictionary learned from (``novelty_d2_``; an even sample of up to 8000 of all
        of them) matches no texton: it is *novel*.
        ``histogram_patches(..., novelty=True)`` counts such patches in an extra bin.
    pyramid_level : int, default 0
        Patches come from this level of the image pyramid (2 × 2 block means): 1 = the
        half-resolution image, where a 6 × 6 patch spans 12 × 12 px of the frame.  Windows (``window_px``) and
        all pixel coordinates in results stay in full-resolution pixels.
    rng : int, numpy Generator or None
        Seeds initialisation and patch sampling.

    Attributes
    ----------
    textons_ : (n_textons, d) float32
        Textons in feature space (``d = patch_px²``, + 1 with brightness, + 2 for yuv).
    map_yx_ : (n_textons, 2) float64
        Position of each texton on the SOM map (kmeans: the same layout, unused).
    version_ : int
        Number of updates that changed the textons (0 = not fitted).
    n_patches_seen_, n_updates_ : int
    change_ : float
        Label-change fraction at the last check (nan before the second check).
    frozen_ : bool
    freeze_reason_ : str ("" while learning, "converged", "max_patches" or "manual")
    novelty_d2_ : float
        Squared feature distance beyond which a patch is novel (see ``novelty_quantile``; without
        the brightness term), re-measured at every convergence check and at freezing.
    """

    def __init__(self, n_textons=30, patch_px=6, method="som", color="gray", n_patches=100,
                 window_px=(160, 120), contrast_eps=8.0, chroma_scale=16.0, som_shape=None,
                 learning_rate=(0.5, 0.005), sigma=None, decay_patches=10000, tol=0.02, patience=2,
                 check_patches=2000, min_patches=None, max_patches=None, init="pca", init_patches=300,
                 novelty_quantile=0.99, pyramid_level=0, brightness_scale=None, rng=None):
        self.n_textons = n_textons
        self.patch_px = patch_px
        self.method = method
        self.color = color
        self.n_patches = n_patches
        self.window_px = window_px
        self.contrast_eps = contrast_eps
        self.chroma_scale = chroma_scale
        self.som_shape = som_shape
        self.learning_rate = learning_rate
        self.sigma = sigma
        self.decay_patches = decay_patches
        self.tol = tol
        self.patience = patience
        self.check_patches = check_patches
        self.min_patches = min_patches
        self.max_patches = max_patches
        self.init = init
        self.init_patches = init_patches
        self.novelty_quantile = novelty_quantile
        self.pyramid_level = pyramid_level
        self.brightness_scale = brightness_scale
        self.rng = rng

    # ------------------------------------------------------------------ set-up
    @property
    def n_features(self) -> int:
        return _p.n_rows(self.patch_px, self.color == "yuv", self._brightness()) - 2

    def _brightness(self) -> float | None:
        return None if self.brightness_scale is None else float(self.brightness_scale)

    @property
    def scale(self) -> int:
        """Full-resolution pixels per pixel of the pyramid level the patches come from."""
        return 1 << int(self.pyramid_level)

    def channels(self, image):
        """``(luma, chroma_sums)`` of ``image`` at the dictionary's pyramid level and colour mode
        (:func:`~mav_ssl.appearance.patches.to_channels`, :func:`~.patches.chroma_patch_sums`):
        compute once per frame and pass to :meth:`sample_channels` / :meth:`extract`."""
        luma, chroma = _p.to_channels(image, self.color, int(self.pyramid_level))
        return luma, _p.chroma_patch_sums(chroma, int(self.patch_px))

    def _level_window(self, window_px):
        if window_px is None:
            return None
        return (max(int(window_px[0]) // self.scale, 1), max(int(window_px[1]) // self.scale, 1))

    def _validate(self):
        if int(self.pyramid_level) < 0:
            raise ValueError(f"pyramid_level={self.pyramid_level} should be >= 0.")
        if self.init not in ("pca", "random"):
            raise ValueError(f"init must be 'pca' or 'random', got {self.init!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.color not in _p.COLOR_MODES:
            raise ValueError(f"color must be one of {_p.COLOR_MODES}, got {self.color!r}")
        if not 2 <= int(self.n_textons) <= (1 << _K_BITS_MAX):
            raise ValueError(f"n_textons={self.n_textons} should be in [2, {1 << _K_BITS_MAX}].")
        if int(self.patch_px) < 2:
            raise ValueError(f"patch_px={self.patch_px} should be >= 2.")
        if int(self.n_patches) < 1:
            raise ValueError(f"n_patches={self.n_patches} should be >= 1.")
        if not self.contrast_eps > 0:
            raise ValueError(f"contrast_eps={self.contrast_eps} should be > 0.")
        if self.brightness_scale is not None and not float(self.brightness_scale) > 0:
            raise ValueError(f"brightness_scale={self.brightness_scale} should be > 0 or None.")
        if self.som_shape is not None and int(np.prod(self.som_shape)) != int(self.n_textons):
            raise ValueError(f"som_shape={self.som_shape} does not hold n_textons={self.n_textons}.")

    def _map_shape(self) -> tuple[int, int]:
        if self.som_shape is not None:
            return int(self.som_shape[0]), int(self.som_shape[1])
        K = int(self.n_textons)
        a = int(np.floor(np.sqrt(K)))
        while K % a:
            a -= 1
        return a, K // a

    def _ensure_rng(self) -> np.random.Generator:
        if getattr(self, "_rng", None) is None:
            self._rng = np.random.default_rng(self.rng)
        return self._rng

    def _initial_textons(self, X: np.ndarray) -> np.ndarray:
        rng = self._ensure_rng()
        K = int(self.n_textons)
        if X.shape[0] < K:
            raise ValueError(f"the first update needs n_samples={X.shape[0]} >= n_textons={K}.")
        if self.method == "kmeans":
            from sklearn.cluster import kmeans_plusplus
            C, _ = kmeans_plusplus(X.astype(np.float64), K, random_state=int(rng.integers(2 ** 31 - 1)))
            return C.astype(np.float32)
        if self.init == "random":
            return X[rng.choice(X.shape[0], K, replace=False)].copy()
        # Kohonen's linear initialisation: the map laid out flat on the plane of the first two
        # principal components (±2 standard deviations), so it starts ordered and cannot twist.
        a, b = self._map_shape()
        mu = X.mean(axis=0)
        _, sv, Vt = np.linalg.svd(X - mu, full_matrices=False)
        sd = sv[:2] / np.sqrt(max(X.shape[0] - 1, 1))
        yy, xx = np.divmod(np.arange(K), b)
        u = yy / max(a - 1, 1) - 0.5
        v = xx / max(b - 1, 1) - 0.5
        if b > a:  # the map's long side along the first principal axis
            u, v = v, u
        return (mu + 4.0 * (u[:, None] * sd[0] * Vt[0] + v[:, None] * sd[1] * Vt[1])).astype(np.float32)

    def _init_state(self, C0: np.ndarray):
        self._validate()
        K = int(self.n_textons)
        self.textons_ = np.ascontiguousarray(C0, dtype=np.float32)
        a, b = self._map_shape()
        yy, xx = np.divmod(np.arange(K), b)
        self.map_yx_ = np.stack([yy, xx], axis=1).astype(np.float64)
        self._map_d2 = ((self.map_yx_[:, None, :] - self.map_yx_[None, :, :]) ** 2).sum(-1)
        self.counts_ = np.zeros(K, np.float64)
        self.version_ = 0
        self.n_patches_seen_ = 0
        self.n_updates_ = 0
        self.change_ = float("nan")
        self.frozen_ = False
        self.freeze_reason_ = ""
        self._snapshot = self.textons_.copy()
        self._next_check = int(self.check_patches)
        self._n_calm = 0
        self._reservoir = np.empty((0, self.textons_.shape[1]), np.float32)
        self._reservoir_ring = None
        self._novelty_sample = np.empty((0, self.textons_.shape[1]), np.float32)
        self._novelty_store = None
        self._novelty_stride = 1
        self._novelty_phase = 0
        self.novelty_d2_ = float("inf")
        self._build_scorer()

    def _build_scorer(self):
        """(K, d+2[+2]) matrix whose product with a PatchSet's data gives positive texton scores.

        Row k of ``scorer @ data`` is ``s·(x·c_k - |c_k|²/2 + B)`` for the patch feature x with contrast
        s: the same argmax as the Euclidean distance, and ``B`` (added in the contrast column) makes
        every score positive for the packed argmax.  Bound: ``|x·c - |c|²/2| <= |x||c| + |c|²/2`` and
        ``|x|² < p² + (128/brightness_scale)² + 2·(128/chroma_scale)²`` (luma part normalised,
        brightness and chroma offsets <= 128).
        """
        C = self.textons_.astype(np.float64)
        d = self.patch_px ** 2
        half_sq = 0.5 * (C * C).sum(axis=1)
        x2_max = float(d)
        if self.color == "yuv":
            x2_max += 2.0 * (128.0 / float(self.chroma_scale)) ** 2
        if self._brightness() is not None:
            x2_max += (128.0 / self._brightness()) ** 2
        x_max = np.sqrt(x2_max)
        B = x_max * np.sqrt(2.0 * half_sq.max()) + half_sq.max() + 1.0
        self._B = float(np.float32(B))
        cols = [C[:, :d], -C[:, :d].sum(axis=1, keepdims=True), (self._B - half_sq)[:, None]]
        if C.shape[1] > d:
            cols.append(C[:, d:])   # the absolute features
        if C.shape[0] > (1 << _K_BITS_MAX):
            raise ValueError(f"n_textons={C.shape[0]} should be <= {1 << _K_BITS_MAX} for the packed argmax.")
        self._scorer = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float32)

    def _check_fitted(self):
        if not hasattr(self, "textons_"):
            raise ValueError("this TextonDictionary is not fitted yet: call partial_fit first")

    # ------------------------------------------------------------------ schedules
    def _schedule(self, t: float) -> tuple[float, float]:
        """(η, σ) after t patches."""
        eta0, eta1 = (float(v) for v in self.learning_rate)
        a, b = self._map_shape()
        s0, s1 = self.sigma if self.sigma is not None else (max(a, b) / 2.0, 0.5)
        T = float(self.decay_patches)
        if t <= T:
            f = t / T
            return eta0 * (eta1 / eta0) ** f, float(s0) * (float(s1) / float(s0)) ** f
        return eta1 * T / t, float(s1)

    # ------------------------------------------------------------------ learning
    def sample(self, image: np.ndarray, n_patches: int | None = None, window_px="default") -> _p.PatchSet:
        """``n_patches`` (default ``self.n_patches``) random patches from a centred window of ``image``
        (``window_px``: (w, h) full-resolution px, None = whole image, default ``self.window_px``)."""
        return self.sample_channels(self.channels(image), n_patches, window_px)

    def sample_channels(self, channels, n_patches: int | None = None, window_px="default") -> _p.PatchSet:
        """As :meth:`sample`, from planes computed by :meth:`channels`."""
        return self.extract(channels, *self.random_positions(channels, n_patches, window_px))

    def random_positions(self, channels, n_patches: int | None = None, window_px="default"):
        """Random top-left corners ``(ys, xs)`` (pixels of the pyramid level) of ``n_patches`` patches
        inside the centred window ``window_px`` (full-resolution px; None = whole image)."""
        self._validate()
        win = _p.central_window(channels[0].shape,
                                self._level_window(self.window_px if window_px == "default" else window_px))
        return _p.sample_positions(win, self.patch_px, int(n_patches or self.n_patches), self._ensure_rng())

    def random_columns(self, patches: _p.PatchSet, n_patches: int | None = None) -> _p.PatchSet:
        """``n_patches`` (default ``self.n_patches``) patches drawn at random, with replacement as
        :meth:`random_positions` draws positions, from already extracted ``patches`` (e.g. a grid)."""
        return patches.take(self._ensure_rng().integers(0, patches.n, int(n_patches or self.n_patches)))

    def extract(self, channels, ys, xs) -> _p.PatchSet:
        """The patches with top-left corners ``(ys, xs)`` (pixels of the pyramid level)."""
        luma, chroma_sums = channels
        return _p.extract_patches(luma, chroma_sums, ys, xs, self.patch_px, self.contrast_eps, self.chroma_scale,
                                  self._brightness())

    def partial_fit(self, image, y=None):
        """One online update from ``n_patches`` random patches of ``image`` (no-op once frozen)."""
        if getattr(self, "frozen_", False):
            return self
        return self.partial_fit_patches(self.sample(image))

    def partial_fit_patches(self, patches: _p.PatchSet):
        """One online update from already extracted patches (no-op once frozen)."""
        return self.partial_fit_features(patches.features())

    def partial_fit_features(self, X: np.ndarray):
        """One online update from feature vectors ``X`` (n, d) (no-op once frozen)."""
        X = np.asarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X must be (n, {self.n_features}), got shape={X.shape}")
        if X.shape[0] == 0:
            return self
        if not hasattr(self, "textons_"):
            self._validate()
            pending = getattr(self, "_pending", np.empty((0, X.shape[1]), np.float32))
            pending = np.concatenate([pending, X], axis=0)
            if pending.shape[0] < max(int(self.init_patches), int(self.n_textons)):
                self._pending = pending  # not enough patches to start from yet
                self.version_, self.frozen_, self.freeze_reason_ = 0, False, ""
                self.n_patches_seen_ = 0
                return self
            self.__dict__.pop("_pending", None)
            self._init_state(self._initial_textons(pending))
            X = pending
        if self.frozen_:
            return self
        C = self.textons_
        # winners in feature space: argmax x·c - |c|²/2
        S = C @ X.T - 0.5 * (C * C).sum(axis=1)[:, None]
        win = _argmax_rows(S)
        t = self.n_patches_seen_ + X.shape[0]
        if self.method == "som":
            eta, sigma = self._schedule(0.5 * (self.n_patches_seen_ + t))
            H = np.exp(-self._map_d2[:, win] / (2.0 * sigma * sigma))          # (K, n)
            Sk = H.sum(axis=1)
            xbar = (H @ X) / np.maximum(Sk, 1e-12)[:, None]
            lam = 1.0 - (1.0 - eta) ** Sk
        else:
            m = np.bincount(win, minlength=C.shape[0]).astype(np.float64)
            self.counts_ += m
            sums = np.zeros_like(C, dtype=np.float64)
            np.add.at(sums, win, X)
            xbar = sums / np.maximum(m, 1.0)[:, None]
            lam = np.where(m > 0, m / np.maximum(self.counts_, 1.0), 0.0)
        newC = (C + lam[:, None] * (xbar - C)).astype(np.float32)
        if not np.array_equal(newC, C):
            self.textons_ = newC
            self.version_ += 1
            self._build_scorer()
        self.n_patches_seen_ = t
        self.n_updates_ += 1
        self._update_reservoir(X)
        self._update_novelty_sample(X)
        if t >= self._next_check:
            self._convergence_check()
        return self

    def _update_novelty_sample(self, X: np.ndarray, size: int = 8000):
        # every stride-th patch of the whole flight; when full, keep every other one and double the
        # stride: an even sample of everything learned from, deterministic.  (The 2000 latest
        # patches are ~20 frames: whatever happened to be in view then set the novelty threshold.)
        st = self._novelty_stride
        first = (-self._novelty_phase) % st
        new = X[first::st]
        n0 = self._novelty_sample.shape[0]
        store = getattr(self, "_novelty_store", None)
        if store is None or store.shape[0] < n0 + new.shape[0]:   # amortised growth, no copy per frame
            store = np.empty((max(2 * (n0 + new.shape[0]), 256), X.shape[1]), np.float32)
            store[:n0] = self._novelty_sample
            self._novelty_store = store
        store[n0:n0 + new.shape[0]] = new
        self._novelty_sample = store[:n0 + new.shape[0]]
        self._novelty_phase = (self._novelty_phase + X.shape[0]) % st
        while self._novelty_sample.shape[0] > size:
            kept = self._novelty_sample[::2].copy()
            store[:kept.shape[0]] = kept
            self._novelty_sample = store[:kept.shape[0]]
            self._novelty_stride *= 2
            self._novelty_phase %= self._novelty_stride

    def _update_reservoir(self, X: np.ndarray, size: int = 2000):
        # the latest patches seen (a ring, in no particular order): the check asks whether
        # *current* inputs change label
        X = X[-size:]
        ring = getattr(self, "_reservoir_ring", None)
        if ring is None or ring.shape != (size, X.shape[1]):
            ring = np.empty((size, X.shape[1]), np.float32)
            n0 = min(self._reservoir.shape[0], size)
            ring[:n0] = self._reservoir[-n0:] if n0 else ring[:0]
            self._reservoir_ring, self._ring_n, self._ring_head = ring, n0, n0 % size
        idx = (self._ring_head + np.arange(X.shape[0])) % size
        ring[idx] = X
        self._ring_head = int((self._ring_head + X.shape[0]) % size)
        self._ring_n = min(self._ring_n + X.shape[0], size)
        self._reservoir = ring[: self._ring_n]

    def _convergence_check(self):
        R = self._reservoir
        a = _argmax_rows(self._snapshot @ R.T - 0.5 * (self._snapshot ** 2).sum(1)[:, None])
        b = _argmax_rows(self.textons_ @ R.T - 0.5 * (self.textons_ ** 2).sum(1)[:, None])
        self.change_ = float(np.mean(a != b))
        self._update_novelty()
        self._snapshot = self.textons_.copy()
        self._next_check = self.n_patches_seen_ + int(self.check_patches)
        min_p = self.decay_patches if self.min_patches is None else self.min_patches
        self._n_calm = self._n_calm + 1 if self.change_ <= self.tol else 0
        if self.n_patches_seen_ >= min_p and self._n_calm >= int(self.patience):
            self.freeze("converged")
        elif self.max_patches is not None and self.n_patches_seen_ >= self.max_patches:
            self.freeze("max_patches")

    def _update_novelty(self):
        R = self._novelty_sample if self._novelty_sample.shape[0] else self._reservoir
        if R.shape[0]:
            C = self.textons_
            d2 = (R * R).sum(1)[:, None] - 2.0 * R @ C.T + (C * C).sum(1)[None, :]
            j = d2.argmin(axis=1)
            xb = R[:, self.patch_px ** 2] if self._brightness() is not None else None
            self.novelty_d2_ = float(np.quantile(self._novelty_distance(d2[np.arange(R.shape[0]), j], xb, j),
                                                 float(self.novelty_quantile)))

    def _novelty_distance(self, d2, x_brightness, labels):
        """Squared distance to the nearest texton *without its brightness term*, the one novelty is
        judged on.  Brightness, when kept, sets which texton is nearest, but it spans the whole range
        of light over one surface (sunlit tops, shaded sides): left in, it swamps the quantile, and a
        new ground under other light counts as familiar (``eval appearance``: E2's familiar fraction
        went from 0.66 to 0.97).  Pattern and chroma tell a new surface."""
        if self._brightness() is None:
            return d2
        cb = self.textons_[labels, self.patch_px ** 2]
        return np.maximum(d2 - (x_brightness - cb) ** 2, 0.0)

    def freeze(self, reason: str = "manual"):
        """Stop learning: later ``partial_fit`` calls leave the textons (and ``version_``) unchanged."""
        self._check_fitted()
        self._update_novelty()
        self.frozen_ = True
        self.freeze_reason_ = reason
        return self

    def unfreeze(self):
        """Resume learning (e.g. in a new environment); the convergence check starts over."""
        self._check_fitted()
        self.frozen_ = False
        self.freeze_reason_ = ""
        self._snapshot = self.textons_.copy()
        self._next_check = self.n_patches_seen_ + int(self.check_patches)
        self.change_ = float("nan")
        self._n_calm = 0
        return self

    # ------------------------------------------------------------------ using it
    def label_patches(self, patches: _p.PatchSet, return_d2: bool = False):
        """Nearest texton of each patch: (n,) intp; with ``return_d2`` also the squared feature
        distance to it, (n,) float32 (from the same product; accurate to ~1e-3), without the
        brightness term when brightness is kept (the novelty distance: ``_novelty_distance``)."""
        self._check_fitted()
        if patches.data.shape[0] != self._scorer.shape[1]:
            raise ValueError(f"patches have {patches.data.shape[0]} rows, this dictionary "
                             f"({self.color}, {self.patch_px} px) expects {self._scorer.shape[1]}")
        S = self._scorer @ patches.data
        if not return_d2:
            return _argmax_positive_packed(S)
        # the column maximum with its index bits cleared is the best score s·(x·c - |c|²/2 + B)
        # to 2**-(23-b), and |x - c|² = |x|² - 2 (x·c - |c|²/2)
        labels, best = _argmax_positive_packed(S, return_max=True)
        d = self.patch_px ** 2
        # float32 throughout: ~1e-3 on a distance that only meets a novelty threshold
        extra = patches.data[d:]                       # mean, contrast, absolute features
        s = extra[1]
        inv_s2 = 1.0 / (s * s)
        x2 = d * np.maximum(s * s - np.float32(self.contrast_eps) ** 2, 0.0) * inv_s2
        if patches.n_absolute:
            x2 += np.einsum("ij,ij->j", extra[2:], extra[2:]) * inv_s2
        d2 = np.maximum(x2 - 2.0 * (best / s - np.float32(self._B)), 0.0)
        if self._brightness() is not None:
            d2 = self._novelty_distance(d2, extra[2] / s, labels)
        return labels, d2

    def predict_features(self, X: np.ndarray) -> np.ndarray:
        """Nearest texton of feature vectors (n, d) by plain Euclidean distance: (n,) intp."""
        self._check_fitted()
        X = np.asarray(X, dtype=np.float32)
        C = self.textons_
        return _argmax_rows(C @ X.T - 0.5 * (C * C).sum(axis=1)[:, None])

    def histogram_patches(self, patches: _p.PatchSet, novelty: bool = False) -> np.ndarray:
        """Texton distribution of the given patches: (n_textons,) float64 summing to 1.

        ``novelty=True``: (n_textons + 1,) where the last bin is the fraction of novel patches
        (farther than ``novelty_d2_`` from every texton) and the others count the rest.
        """
        K = int(self.n_textons)
        if not novelty:
            return texton_histogram(self.label_patches(patches), K)
        labels, d2 = self.label_patches(patches, return_d2=True)
        return texton_histogram(np.where(d2 > self.novelty_d2_, K, labels), K + 1)

    def transform(self, image: np.ndarray, n_patches: int | None = None, window_px="default") -> np.ndarray:
        """Texton distribution of ``image``: ``n_patches`` random patches of the window, (K,) float64."""
        self._check_fitted()
        return self.histogram_patches(self.sample(image, n_patches, window_px))

    def label_image(self, image: np.ndarray, stride_px: int = 1, return_d2: bool = False) -> TextonGrid:
        """Nearest texton of every patch on a grid of step ``stride_px`` (pixels of the pyramid
        level) over the whole image."""
        return self.label_grid(self.channels(image), stride_px, return_d2)

    def grid_patches(self, channels, stride_px: int = 1):
        """All patches on the grid of step ``stride_px`` (:func:`~mav_ssl.appearance.patches.extract_grid`
        with this dictionary's settings): ``(PatchSet, (Hg, Wg), origin_yx_px)``."""
        luma, chroma_sums = channels
        return _p.extract_grid(luma, chroma_sums, self.patch_px, int(stride_px), self.contrast_eps,
                               self.chroma_scale, self._brightness())

    def label_grid(self, channels, stride_px: int = 1, return_d2: bool = False, grid_patches=None) -> TextonGrid:
        """As :meth:`label_image`, from planes computed by :meth:`channels` (and, if given, the
        :meth:`grid_patches` of them at this stride)."""
        self._check_fitted()
        luma = channels[0]
        ps, (Hg, Wg), origin = grid_patches if grid_patches is not None else self.grid_patches(channels, stride_px)
        if return_d2:
            labels, d2 = self.label_patches(ps, return_d2=True)
            d2 = d2.reshape(Hg, Wg)
        else:
            labels, d2 = self.label_patches(ps), None
        return TextonGrid(labels.reshape(Hg, Wg), int(stride_px), int(self.patch_px), origin, luma.shape,
                          self.scale, d2)

    def quantization_error(self, X: np.ndarray) -> float:
        """Mean squared distance of feature vectors to their nearest texton."""
        lab = self.predict_features(X)
        return float(np.mean(((np.asarray(X, np.float32) - self.textons_[lab]) ** 2).sum(1)))

    def topographic_error(self, X: np.ndarray) -> float:
        """Fraction of feature vectors whose two nearest textons are not map neighbours (SOM quality)."""
        self._check_fitted()
        X = np.asarray(X, dtype=np.float32)
        D = (X * X).sum(1)[:, None] - 2 * X @ self.textons_.T + (self.textons_ ** 2).sum(1)[None, :]
        two = np.argsort(D, axis=1)[:, :2]
        d2 = self._map_d2[two[:, 0], two[:, 1]]
        return float(np.mean(d2 > 2.0 + 1e-9))  # 8-neighbourhood on the map

    # ------------------------------------------------------------------ persistence
    def save(self, path):
        """Write parameters and learned state to ``path`` (.npz)."""
        self._check_fitted()
        return save_npz(path, "TextonDictionary", self.get_params(),
                        {"textons": self.textons_, "counts": self.counts_, "reservoir": self._reservoir,
                         "novelty_sample": self._novelty_sample,
                         "snapshot": self._snapshot},
                        {"version": self.version_, "n_patches_seen": self.n_patches_seen_,
                         "n_updates": self.n_updates_, "change": self.change_, "frozen": self.frozen_,
                         "freeze_reason": self.freeze_reason_, "next_check": self._next_check,
                         "n_calm": self._n_calm, "novelty_d2": self.novelty_d2_,
                         "novelty_stride": self._novelty_stride, "novelty_phase": self._novelty_phase})

    @classmethod
    def load(cls, path) -> "TextonDictionary":
        params, arrays, sc = load_npz(path, "TextonDictionary")
        self = cls(**params)
        self._init_state(arrays["textons"])
        self.counts_ = arrays["counts"]
        self._reservoir = arrays["reservoir"].astype(np.float32)
        self._novelty_sample = arrays.get("novelty_sample", self._reservoir).astype(np.float32)
        self._novelty_stride = int(sc.get("novelty_stride", 1))
        self._novelty_phase = int(sc.get("novelty_phase", 0))
        self._snapshot = arrays["snapshot"].astype(np.float32)
        self.version_ = int(sc["version"])
        self.n_patches_seen_ = int(sc["n_patches_seen"])
        self.n_updates_ = int(sc["n_updates"])
        self.change_ = float(sc["change"]) if sc["change"] is not None else float("nan")
        self.frozen_ = bool(sc["frozen"])
        self.freeze_reason_ = str(sc["freeze_reason"])
        self._next_check = int(sc["next_check"])
        self._n_calm = int(sc["n_calm"])
        self.novelty_d2_ = float(sc["novelty_d2"])
        self._build_scorer()
        return self
