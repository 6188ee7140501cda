"""Dense roughness map: ε̂ for a window around every point of the image (Ho et al. 2015 §III-E).

The paper slides a 50 × 50 px window in 4 px steps and, for each window, draws 50 random patches,
builds their texton distribution and regresses ε̂ — which it calls computationally expensive.
That procedure is :func:`sliding_window_map` (the baseline).

The fast map (:func:`roughness_map`) uses that the learner is linear and a histogram sums to one:
``f(q) = Σ_k q_k w_k`` with ``w_k = coef_k + intercept`` (``LinearRoughnessRegressor.texton_weights``),
so a window's ε̂ is the *mean over its patches of the weight of each patch's texton*.  So: label
every patch of a regular grid once (stride ``stride_px``), replace labels by weights, box-filter.

Definition of the fast map (exact, not an approximation): the value at grid cell (i, j) is
``f(q)`` where q is the texton distribution of *all* grid patches in the k × k block of grid cells
``[i - k//2, i - k//2 + k) × [j - k//2, j - k//2 + k)`` clipped to the image, with
``k = (window_px - patch_px) // stride_px + 1`` — i.e. every grid patch lying inside a
``window_px`` square.  :func:`window_regression` computes the same thing the slow way (explicit
patch extraction, histogram, ``predict``) for chosen cells; tests assert the two agree.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import patches as _p
from .textons import TextonDictionary, texton_histogram

__all__ = ["RoughnessMap", "roughness_map", "window_cells", "window_regression", "sliding_window_map"]


@dataclass(frozen=True, eq=False)
class RoughnessMap:
    """ε̂ of windows centred on a regular grid of image points.

    Attributes
    ----------
    values : (Hm, Wm) float64
        ε̂ of each window (same unit as the learner's target, e.g. px/frame).
    centres_y_px, centres_x_px : (Hm,), (Wm,) float64
        Pixel row / column of the window centres (pixel centres at integers).
    window_px, step_px : int
    image_hw : (int, int)
    """

    values: np.ndarray
    centres_y_px: np.ndarray
    centres_x_px: np.ndarray
    window_px: int
    step_px: int
    image_hw: tuple[int, int]

    def to_image(self) -> np.ndarray:
        """The map resampled to every pixel (bilinear between window centres, edges replicated):
        (H, W) float32."""
        H, W = self.image_hw
        s = float(self.step_px)
        # pixel (x, y) -> map index ((x - cx0)/s, (y - cy0)/s)
        M = np.array([[1.0 / s, 0.0, -self.centres_x_px[0] / s],
                      [0.0, 1.0 / s, -self.centres_y_px[0] / s]])
        return cv2.warpAffine(self.values.astype(np.float32), M, (W, H),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _block(window_px: int, patch_px: int, stride_px: int) -> int:
    if window_px < patch_px:
        raise ValueError(f"window_px={window_px} is smaller than patch_px={patch_px}")
    return (int(window_px) - int(patch_px)) // int(stride_px) + 1


def _counts_1d(n: int, k: int) -> np.ndarray:
    """Cells of [i - k//2, i - k//2 + k) inside [0, n) for each i."""
    i = np.arange(n)
    lo = np.maximum(i - k // 2, 0)
    hi = np.minimum(i - k // 2 + k, n)
    return (hi - lo).astype(np.float64)


def roughness_map(dictionary: TextonDictionary, regressor, image: np.ndarray, window_px: int = 50,
                  stride_px: int = 2) -> RoughnessMap:
    """Fast dense map: label grid patches once, texton weights, box filter (see module doc).

    Parameters
    ----------
    dictionary : fitted TextonDictionary
    regressor : fitted linear learner with ``texton_weights()`` (LinearRoughnessRegressor)
    image : (H, W) uint8 gray or (H, W, 3) uint8 BGR
    window_px : int, default 50 (the paper's window), full-resolution pixels
    stride_px : int, default 2
        Grid step of the labelled patches in pixels of the dictionary's pyramid level; the map's
        step is ``stride_px * dictionary.scale`` full-resolution pixels.

    Returns
    -------
    RoughnessMap on the patch grid (one value per grid patch, window clipped at the border)
    """
    if not hasattr(regressor, "texton_weights"):
        raise ValueError(f"the fast map needs a linear learner with texton_weights(); got "
                         f"{type(regressor).__name__} (use sliding_window_map for it)")
    w = np.asarray(regressor.texton_weights(), dtype=np.float64)
    grid = dictionary.label_image(image, stride_px)
    k = _block(window_px // grid.scale, dictionary.patch_px, stride_px)
    Wk = w[grid.labels]
    sums = cv2.boxFilter(Wk, cv2.CV_64F, (k, k), anchor=(k // 2, k // 2), normalize=False,
                         borderType=cv2.BORDER_CONSTANT)
    Hg, Wg = grid.labels.shape
    values = sums / np.outer(_counts_1d(Hg, k), _counts_1d(Wg, k))
    cy, cx = grid.patch_centres_px()
    # window centre relative to its anchor patch, full-resolution pixels
    shift = grid.scale * stride_px * ((k - 1) / 2.0 - k // 2)
    H, W = image.shape[:2]
    return RoughnessMap(values, cy + shift, cx + shift, int(window_px), int(stride_px * grid.scale), (H, W))


def window_cells(level_hw, patch_px: int, stride_px: int, window_px: int, cell_yx) -> tuple[np.ndarray, np.ndarray]:
    """Top-left pixels ``(ys, xs)`` (of the pyramid level, size ``level_hw``) of the grid patches
    inside the window of grid cell ``cell_yx`` — the patch set the fast map averages over.
    ``window_px`` in pixels of the level."""
    Hg, Wg = _p.grid_shape(level_hw, patch_px, stride_px)
    y0, x0 = _p.grid_origin(level_hw, patch_px, stride_px)
    k = _block(window_px, patch_px, stride_px)
    i, j = int(cell_yx[0]), int(cell_yx[1])
    rows = np.arange(max(i - k // 2, 0), min(i - k // 2 + k, Hg))
    cols = np.arange(max(j - k // 2, 0), min(j - k // 2 + k, Wg))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return y0 + stride_px * rr.ravel(), x0 + stride_px * cc.ravel()


def window_regression(dictionary: TextonDictionary, regressor, image: np.ndarray, cells, window_px: int = 50,
                      stride_px: int = 2) -> np.ndarray:
    """ε̂ of the windows of the given grid cells computed the direct way: extract each window's
    grid patches, texton histogram, ``regressor.predict`` — the reference for :func:`roughness_map`.

    ``cells`` : (n, 2) grid indices (row, col); ``window_px`` full-resolution pixels.  Returns (n,).
    """
    luma, chroma = dictionary.channels(image)
    out = []
    for cell in np.asarray(cells).reshape(-1, 2):
        ys, xs = window_cells(luma.shape, dictionary.patch_px, stride_px, window_px // dictionary.scale, cell)
        ps = dictionary.extract((luma, chroma), ys, xs)
        q = texton_histogram(dictionary.label_patches(ps), int(dictionary.n_textons))
        out.append(float(regressor.predict(q[None])[0]))
    return np.array(out)


def sliding_window_map(dictionary: TextonDictionary, regressor, image: np.ndarray, window_px: int = 50,
                       step_px: int = 4, n_patches: int = 50, rng=None) -> RoughnessMap:
    """The paper's procedure: a ``window_px`` square slid in ``step_px`` steps over the image
    (windows fully inside), ``n_patches`` random patches per window, texton distribution, regression.

    Vectorised over windows (all windows' patches gathered and labelled in one go, one ``predict``
    on all histograms), so the baseline is as fast as this procedure gets in numpy; works with any
    learner (linear or kNN).
    """
    rng = np.random.default_rng(rng)
    luma, chroma = dictionary.channels(image)
    sc = dictionary.scale
    win, step = int(window_px) // sc, max(int(step_px) // sc, 1)   # in pixels of the pyramid level
    H, W = luma.shape
    p = dictionary.patch_px
    if H < win or W < win or win < p:
        raise ValueError(f"image {W}x{H} px (pyramid level) does not hold the {win} px window of {p} px patches")
    wy = np.arange(0, H - win + 1, step)
    wx = np.arange(0, W - win + 1, step)
    WY, WX = np.meshgrid(wy, wx, indexing="ij")
    n_win = WY.size
    span = win - p + 1
    ys = WY.reshape(-1, 1) + rng.integers(0, span, size=(n_win, n_patches))
    xs = WX.reshape(-1, 1) + rng.integers(0, span, size=(n_win, n_patches))
    ps = dictionary.extract((luma, chroma), ys.ravel(), xs.ravel())
    labels = dictionary.label_patches(ps).reshape(n_win, n_patches)
    K = int(dictionary.n_textons)
    counts = np.bincount((labels + K * np.arange(n_win)[:, None]).ravel(), minlength=n_win * K)
    Q = counts.reshape(n_win, K) / float(n_patches)
    values = np.asarray(regressor.predict(Q), dtype=np.float64).reshape(WY.shape)
    c = (win - 1) / 2.0
    off = (sc - 1) / 2.0   # a level pixel is the mean of an sc x sc block of the frame
    return RoughnessMap(values, sc * (wy + c) + off, sc * (wx + c) + off, int(window_px), int(step * sc),
                        image.shape[:2])
