"""Image patches for the texton method: sampling, vectorised extraction, brightness/contrast normalisation.

A patch is ``p × p`` pixels (default 6 × 6).  Two colour modes:

``"gray"``
    feature = ``(patch - mean) / s`` with ``s = sqrt(var + eps²)``: brightness and contrast
    removed; ``eps`` (grey levels) keeps flat, noise-only patches near the origin instead of
    blowing their sensor noise up to unit contrast.  ``d = p²`` features.
``"yuv"``
    the luma (Y) patch normalised as above, plus the patch's mean chroma ``(U - 128, V - 128) /
    chroma_scale``: ``d = p² + 2`` features.  At 6 × 6 px chroma is nearly constant inside a patch,
    so its mean carries the colour; leaving it out of the contrast normalisation keeps colour absolute.

Either mode can keep the patch's *brightness* too (``brightness_scale``, grey levels of mean luma
worth one feature unit): one more feature ``(mean - 128) / brightness_scale`` before the chroma.
The luma *pattern* stays normalised (the paper's textons); the mean joins the colour as an
absolute feature, because it is what tells many surfaces apart (a sunlit roof from dark grass of
the same structure and hue) and normalising it away cost ``eval appearance`` half its accuracy.

Patches are held as columns of a *patch matrix* (:class:`PatchSet`) whose extra rows carry each
patch's mean and contrast, so that the nearest-texton search is one matrix product (see
``TextonDictionary``).  The random sampler (one fancy-indexing gather) and the dense grid (``p²``
strided slices) build bit-identical columns for the same patch, and every later step is shared, so
both paths label a patch identically — the dense roughness map relies on that.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "COLOR_MODES",
    "PatchSet",
    "to_channels",
    "central_window",
    "sample_positions",
    "extract_patches",
    "patch_sums",
    "chroma_patch_sums",
    "grid_shape",
    "grid_origin",
    "extract_grid",
]

COLOR_MODES = ("gray", "yuv")


@dataclass(frozen=True, eq=False)
class PatchSet:
    """Patches as the columns of one float32 matrix.

    Attributes
    ----------
    data : (p*p + 2 + a, n) float32, a = 0..3 absolute features
        Rows ``[0, p²)``: raw luma of each patch, row-major inside the patch (grey levels 0..255).
        Row ``p²``: patch mean.  Row ``p²+1``: regularised contrast ``s = sqrt(var + eps²)``.
        Rows ``p²+2 ...``: the absolute features, each pre-multiplied by ``s`` (the texton score is
        scaled by ``s``): ``s · (mean - 128) / brightness_scale`` if brightness is kept, then (yuv)
        ``s · (mean U - 128) / chroma_scale`` and the same for V.
    patch_px : int
    """

    data: np.ndarray
    patch_px: int

    @property
    def n(self) -> int:
        return int(self.data.shape[1])

    @property
    def n_absolute(self) -> int:
        """Number of absolute (not normalised) features: brightness and/or chroma, 0..3."""
        return self.data.shape[0] - self.patch_px ** 2 - 2

    def features(self) -> np.ndarray:
        """Feature vectors, one row per patch: (n, p² + n_absolute) float32."""
        d = self.patch_px ** 2
        s = self.data[d + 1]
        Y = (self.data[:d] - self.data[d]) / s
        if not self.n_absolute:
            return np.ascontiguousarray(Y.T)
        return np.ascontiguousarray(np.concatenate([Y, self.data[d + 2:] / s], axis=0).T)

    def take(self, idx) -> "PatchSet":
        """The patches at column indices ``idx``."""
        return PatchSet(np.ascontiguousarray(self.data[:, idx]), self.patch_px)


def to_channels(image: np.ndarray, color: str, level: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Split an OpenCV image into the planes the texton method uses.

    Parameters
    ----------
    image : (H, W) uint8 gray or (H, W, 3) uint8 BGR
    color : "gray" or "yuv"
    level : int, default 0
        Pyramid level the patches are taken from: the image halved ``level`` times by 2 × 2 block
        averaging (``cv2.INTER_AREA``; 7x cheaper than ``cv2.pyrDown`` and as good for texture
        statistics).  Pixel (i, j) of level L is the mean of the 2^L × 2^L block whose top-left
        full-resolution pixel is (2^L i, 2^L j), so its centre is at 2^L i + (2^L - 1)/2.

    Returns
    -------
    luma : (H', W') uint8
        Grey levels (gray mode) or Y (yuv mode), ``H' = floor(H / 2^level)``.
    chroma : (U, V) two (H', W') uint8 planes for "yuv", None for "gray".
    """
    if color not in COLOR_MODES:
        raise ValueError(f"color must be one of {COLOR_MODES}, got {color!r}")
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 as OpenCV gives it, got dtype={image.dtype}")
    if image.ndim not in (2, 3) or image.ndim == 3 and image.shape[2] != 3:
        raise ValueError(f"image must be (H, W) gray or (H, W, 3) BGR, got shape={image.shape}")
    for _ in range(int(level)):
        h, w = image.shape[:2]
        if h < 2 or w < 2:
            raise ValueError(f"image {w}x{h} px is too small for pyramid level {level}")
        image = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    if image.ndim == 2:
        if color == "yuv":
            raise ValueError("color='yuv' needs an (H, W, 3) BGR image, got a 2-D gray image")
        return np.ascontiguousarray(image), None
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W) gray or (H, W, 3) BGR, got shape={image.shape}")
    if color == "gray":
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None
    Y, U, V = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2YUV))   # (numpy copies of channel views are slow)
    return Y, (U, V)


def patch_sums(plane: np.ndarray, patch_px: int, square: bool = False) -> np.ndarray:
    """Sum (or sum of squares) over the patch whose top-left pixel is (y, x), for every (y, x).

    Integer sums of uint8 values, hence exact in float64 whatever region they are computed on —
    which is what lets the sparse and the dense patch paths agree bit for bit.  (H, W) float64;
    entries whose patch leaves the image are partial sums and never used.
    """
    f = cv2.sqrBoxFilter if square else cv2.boxFilter
    return f(plane, cv2.CV_64F, (patch_px, patch_px), anchor=(0, 0), normalize=False,
             borderType=cv2.BORDER_CONSTANT)


def central_window(shape_hw: tuple[int, int], window_wh: tuple[int, int] | None) -> tuple[int, int, int, int]:
    """The centred window ``(x0, y0, w, h)`` in pixels, clipped to the image; None = whole image."""
    H, W = int(shape_hw[0]), int(shape_hw[1])
    if window_wh is None:
        return 0, 0, W, H
    w, h = min(int(window_wh[0]), W), min(int(window_wh[1]), H)
    return (W - w) // 2, (H - h) // 2, w, h


def sample_positions(window: tuple[int, int, int, int], patch_px: int, n: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniformly random patch top-left corners ``(ys, xs)`` (int64) fully inside ``window``."""
    x0, y0, w, h = window
    if w < patch_px or h < patch_px:
        raise ValueError(f"window {w}x{h} px is smaller than the {patch_px} px patch")
    ys = rng.integers(y0, y0 + h - patch_px + 1, size=n)
    xs = rng.integers(x0, x0 + w - patch_px + 1, size=n)
    return ys, xs


def _exact_sums(luma_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column sums and sums of squares of a (p², n) float32 matrix of grey levels.  Every partial
    sum is an integer below 2**24 (36 · 255² < 2.4e6), so float32 gives them exactly in any
    summation order: the sparse and the dense paths get identical statistics."""
    return luma_p.sum(axis=0).astype(np.float64), (luma_p * luma_p).sum(axis=0).astype(np.float64)


def n_rows(patch_px: int, chroma: bool, brightness_scale: float | None) -> int:
    """Rows of a patch matrix: luma, mean, contrast, then the absolute features."""
    return int(patch_px) ** 2 + 2 + (brightness_scale is not None) + 2 * bool(chroma)


def _fill_stats(buf: np.ndarray, d: int, sums: np.ndarray, sqsums: np.ndarray, contrast_eps: float,
                chroma_sums: np.ndarray | None, chroma_scale: float, brightness_scale: float | None) -> None:
    """Write the mean, contrast, brightness and chroma rows of a patch matrix from exact patch sums."""
    mean = sums * (1.0 / d)
    var = np.maximum(sqsums * (1.0 / d) - mean * mean, 0.0)
    s = np.sqrt(var + float(contrast_eps) ** 2)
    buf[d] = mean
    buf[d + 1] = s
    r = d + 2
    if brightness_scale is not None:
        buf[r] = (mean - 128.0) * (s * (1.0 / float(brightness_scale)))
        r += 1
    if chroma_sums is not None:
        buf[r:] = (chroma_sums * (1.0 / d) - 128.0) * (s * (1.0 / chroma_scale))


def chroma_patch_sums(chroma, patch_px: int):
    """(U_sums, V_sums): two (H, W) int32 planes, the sums of U and V over the patch whose top-left
    pixel is (y, x) (exact), or None for gray.  Computed once per frame; both patch paths sample it."""
    if chroma is None:
        return None
    return tuple(cv2.boxFilter(c, cv2.CV_32S, (patch_px, patch_px), anchor=(0, 0), normalize=False,
                               borderType=cv2.BORDER_CONSTANT) for c in chroma)


def extract_patches(luma: np.ndarray, chroma_sums: np.ndarray | None, ys: np.ndarray, xs: np.ndarray,
                    patch_px: int, contrast_eps: float, chroma_scale: float,
                    brightness_scale: float | None = None) -> PatchSet:
    """Patches with top-left corners ``(ys[i], xs[i])``: one fancy-indexing gather.

    ``luma`` from :func:`to_channels`, ``chroma_sums`` from :func:`chroma_patch_sums` (None: gray);
    ``brightness_scale`` None: brightness normalised away (the paper's), else kept (module docstring).
    """
    ys = np.asarray(ys, dtype=np.intp).reshape(-1)
    xs = np.asarray(xs, dtype=np.intp).reshape(-1)
    H, W = luma.shape
    p = int(patch_px)
    d = p * p
    buf = np.empty((n_rows(p, chroma_sums is not None, brightness_scale), ys.size), np.float32)
    if ys.size == 0:
        return PatchSet(buf, p)
    if ys.min() < 0 or xs.min() < 0 or ys.max() + p > H or xs.max() + p > W:
        raise ValueError(f"patch corners must keep {p} px patches inside the {W}x{H} image")
    off = np.arange(p)
    flat = (ys * W + xs)[None, :] + (np.repeat(off, p) * W + np.tile(off, p))[:, None]
    luma_p = buf[:d]
    luma_p[...] = luma.reshape(-1)[flat]
    sums, sq = _exact_sums(luma_p)
    cs = None if chroma_sums is None else np.stack([c[ys, xs] for c in chroma_sums])
    _fill_stats(buf, d, sums, sq, contrast_eps, cs, chroma_scale, brightness_scale)
    return PatchSet(buf, p)


def grid_shape(shape_hw: tuple[int, int], patch_px: int, stride_px: int) -> tuple[int, int]:
    """Number of grid patches ``(Hg, Wg)`` that fit in an image at this stride."""
    H, W = int(shape_hw[0]), int(shape_hw[1])
    if H < patch_px or W < patch_px:
        raise ValueError(f"image {W}x{H} px is smaller than the {patch_px} px patch")
    return (H - patch_px) // stride_px + 1, (W - patch_px) // stride_px + 1


def grid_origin(shape_hw: tuple[int, int], patch_px: int, stride_px: int) -> tuple[int, int]:
    """Top-left pixel ``(y0, x0)`` of grid patch (0, 0): the unused margin is split evenly."""
    H, W = int(shape_hw[0]), int(shape_hw[1])
    return ((H - patch_px) % stride_px) // 2, ((W - patch_px) % stride_px) // 2


def extract_grid(luma: np.ndarray, chroma_sums: np.ndarray | None, patch_px: int, stride_px: int,
                 contrast_eps: float, chroma_scale: float, brightness_scale: float | None = None,
                 ) -> tuple[PatchSet, tuple[int, int], tuple[int, int]]:
    """All patches whose top-left corners lie on a regular grid of step ``stride_px``.

    ``luma`` from :func:`to_channels`, ``chroma_sums`` from :func:`chroma_patch_sums` (None: gray).

    Returns
    -------
    patches : PatchSet with ``Hg*Wg`` columns in row-major grid order
    grid_hw : (Hg, Wg)
    origin_yx_px : top-left pixel of grid patch (0, 0); patch (i, j) starts at
        ``(y0 + stride*i, x0 + stride*j)``
    """
    if stride_px < 1:
        raise ValueError(f"stride_px must be >= 1, got {stride_px}")
    Hg, Wg = grid_shape(luma.shape, patch_px, stride_px)
    y0, x0 = grid_origin(luma.shape, patch_px, stride_px)
    s = int(stride_px)
    p = int(patch_px)
    d = p * p
    buf = np.empty((n_rows(p, chroma_sums is not None, brightness_scale), Hg * Wg), np.float32)
    # Row dy*p + dx of the patch matrix is the image shifted by (dy, dx) and sampled every s pixels:
    # one read-only strided view (p, p, Hg, Wg) of the image, copied once.
    luma = np.ascontiguousarray(luma)
    rs = luma.strides[0]
    view = np.lib.stride_tricks.as_strided(luma[y0:, x0:], shape=(p, p, Hg, Wg),
                                           strides=(rs, 1, s * rs, s), writeable=False)
    buf[:d] = view.reshape(d, Hg * Wg)
    sl = (slice(y0, y0 + s * (Hg - 1) + 1, s), slice(x0, x0 + s * (Wg - 1) + 1, s))
    cs = None if chroma_sums is None else np.stack([c[sl].reshape(-1) for c in chroma_sums])
    luma_p = buf[:d]
    # exact integer column sums, the same numbers extract_patches computes (see there)
    _fill_stats(buf, d, *_exact_sums(luma_p), contrast_eps, cs, chroma_scale, brightness_scale)
    return PatchSet(buf, patch_px), (Hg, Wg), (y0, x0)
